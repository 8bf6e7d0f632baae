"""The gymnasium face of a ReMemBench task: seeded resets, two fast cameras, proprio and the instruction.

Policies see only the observation. ``info`` carries the success flag, the memory variable and
privileged state for experts and analysis.
"""

from __future__ import annotations

import copy
import os
import string
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from remembench.kitchen.cameras import AGENTVIEW, CAMERAS, EYE_IN_HAND, IMAGE_KEYS  # noqa: E402

# RoboCasa's low-dim key names, in the fixed order of observation.state.
PROPRIO_KEYS = (
    "robot0_base_pos", "robot0_base_quat", "robot0_base_to_eef_pos", "robot0_base_to_eef_quat",
    "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos",
)
OBJECT_COORDS_KEY, OBJECT_COORDS_PAD_KEY = "object_coords", "object_coords_is_pad"
INSTRUCTION_CHARSET = string.ascii_letters + string.digits + string.punctuation + " "


@dataclass
class EnvOptions:
    """Options every task accepts at make time."""

    camera_size: int = 128
    render: bool = True
    horizon: int | None = None
    # privileged "perfect detector" observations for coordinate-memory baselines (prism's sam2act):
    # every task object's position projected into the agent view, (M, 2) in [0, 1], and which are
    # out of view, (M,); objects in the order of info["privileged"]["objects"]. Off by default.
    object_coords: bool = False

    def __post_init__(self):
        if isinstance(self.camera_size, bool) or not isinstance(self.camera_size, (int, np.integer)) \
                or not 16 <= int(self.camera_size) <= 1024:
            raise ValueError(f"camera_size must be an int in [16, 1024], got {self.camera_size!r}")
        for name in ("render", "object_coords"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.horizon is not None and (isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer))
                                         or self.horizon < 1):
            raise ValueError(f"horizon must be a positive int or None, got {self.horizon!r}")


class RememEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str, variant: str = "lite", render_mode: str | None = None, **options):
        from remembench.registry import task_class  # late: the registry imports the task modules

        unknown = set(options) - set(EnvOptions.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown option(s) {sorted(unknown)} for remembench/{task}-{variant}; "
                             f"valid options: {sorted(EnvOptions.__dataclass_fields__)}")
        self.options = EnvOptions(**options)
        cls = task_class(task)
        if variant not in cls.HORIZONS:
            raise ValueError(f"{task}: unknown variant {variant!r}; choose one of {sorted(cls.HORIZONS)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.task, self.variant = task, variant
        self.sim_env = cls(variant=variant, horizon=self.options.horizon)
        self.horizon = self.sim_env.task_horizon
        self.action_dim = self.sim_env.action_dim
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        size = int(self.options.camera_size)
        spaces = {}
        if self.options.render:
            for key in IMAGE_KEYS:
                spaces[key] = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self._proprio_dims = {}
        self.sim_env.reset()
        raw = self.sim_env._get_observations(force_update=True)
        for key in PROPRIO_KEYS:
            self._proprio_dims[key] = np.asarray(raw[key]).shape
            spaces[key] = gym.spaces.Box(-np.inf, np.inf, self._proprio_dims[key], np.float32)
        if self.options.object_coords:
            m = len(self.sim_env.objects)
            spaces[OBJECT_COORDS_KEY] = gym.spaces.Box(0.0, 1.0, (m, 2), np.float32)
            spaces[OBJECT_COORDS_PAD_KEY] = gym.spaces.MultiBinary(m)
        spaces["instruction"] = gym.spaces.Text(max_length=512, min_length=1, charset=INSTRUCTION_CHARSET)
        self.observation_space = gym.spaces.Dict(spaces)
        self._renderer = None
        self._episode_seed = None
        self._steps = 0
        self._last_obs = None

    # ----- rendering -----
    def _camera_renderer(self):
        from remembench.kitchen.rendering import CameraRenderer

        if self._renderer is None:
            size = int(self.options.camera_size)
            self._renderer = CameraRenderer(self.sim_env.sim.model._model, size, size)
        return self._renderer

    def render_cameras(self) -> dict[str, np.ndarray]:
        """Both policy cameras now, {image key: uint8 (H, W, 3)}; image rows top to bottom."""
        r = self._camera_renderer()
        data = self.sim_env.sim.data._data
        return {f"{c}_image": r.render(data, c) for c in CAMERAS}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        imgs = self.render_cameras()
        return np.concatenate([imgs[f"{AGENTVIEW}_image"], imgs[f"{EYE_IN_HAND}_image"]], axis=1)

    # ----- gymnasium API -----
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        memory = options.pop("memory_class", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; valid: ['memory_class']")
        if memory is not None and not (0 <= int(memory) < self.sim_env.num_choices):
            raise ValueError(f"memory_class must be in [0, {self.sim_env.num_choices}), got {memory}")
        self._episode_seed = int(self.np_random.integers(2**31 - 1))
        self.sim_env.episode_rng = np.random.default_rng(self._episode_seed)
        self.sim_env.forced_memory = memory
        self.sim_env.reset()
        self._steps = 0
        obs = self._observation()
        return obs, self._info()

    def step(self, action):
        action = self._check_action(action)
        self.sim_env.step(action)
        self._steps += 1
        success = bool(self.sim_env._check_success())
        truncated = self._steps >= self.horizon and not success
        return self._observation(), float(success), success, truncated, self._info()

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},) for PandaOmron's BASIC controller "
                             f"(arm 0:6, torso 6, base 7:10, gripper 10), got {a.shape}")
        if not np.all(np.isfinite(a)):
            bad = np.flatnonzero(~np.isfinite(a)).tolist()
            raise ValueError(f"action has NaN/inf at indices {bad}; the step was not taken and the env is unchanged")
        return np.clip(a, -1.0, 1.0)

    def _observation(self) -> dict:
        raw = self.sim_env._get_observations(force_update=True)
        obs = {k: np.asarray(raw[k], dtype=np.float32).reshape(self._proprio_dims[k]) for k in PROPRIO_KEYS}
        for k in PROPRIO_KEYS:
            if k.endswith("_quat"):
                obs[k] = canonical_quat(obs[k])
        if self.options.render:
            obs.update(self.render_cameras())
        if self.options.object_coords:
            uv, visible = self.sim_env.object_coords(AGENTVIEW)
            obs[OBJECT_COORDS_KEY], obs[OBJECT_COORDS_PAD_KEY] = uv, (~visible).astype(np.int8)
        obs["instruction"] = self.sim_env.spec.instruction
        return obs

    def _info(self) -> dict:
        e = self.sim_env
        return {
            "success": bool(e._check_success()), "task": self.task, "variant": self.variant,
            "memory_variable": e.MEMORY_VARIABLE, "memory_value": copy.deepcopy(e.memory_now()),
            "memory_class": e.memory_class_now(),
            "cue_window": bool(e.cue_window()), "decision_step": bool(e.decision_step()),
            "memory_needed": bool(e.memory_needed()), "milestones": dict(e.reached),
            "memory_error": e.memory_error(),
            "privileged": e.privileged(), "params": copy.deepcopy(e.spec.params), "step": self._steps,
        }

    # ----- robomimic-style state and metadata -----
    def get_state(self) -> np.ndarray:
        return np.array(self.sim_env.sim.get_state().flatten())

    def set_state(self, state) -> None:
        """Restore the physics (robomimic's ``states``: time, qpos, qvel) and the fixtures' look. The
        task's own progress (milestones reached, burner / timer bookkeeping) is not part of the state:
        replaying a mid-episode state is for rendering and inspection, not for resuming a trial."""
        state = np.asarray(state, dtype=np.float64)
        expected = self.get_state().shape
        if state.shape != expected:
            raise ValueError(f"state must have shape {expected} (time, qpos, qvel), got {state.shape}")
        self.sim_env.sim.set_state_from_flattened(state)
        self.sim_env.sim.forward()
        self.sim_env.update_fixture_visuals()

    def model_xml(self) -> str:
        return self.sim_env.model_xml_string

    def ep_meta(self) -> dict:
        s = self.sim_env.spec
        return {"task": self.task, "variant": self.variant, "lang": s.instruction, "instruction": s.instruction,
                "params": _jsonable(s.params), "memory_variable": self.sim_env.MEMORY_VARIABLE,
                "memory_value": _jsonable(s.memory_value), "memory_class": s.memory_class,
                # how many classes memory_class ranges over, so a reader need not infer it from the classes seen
                "num_choices": int(self.sim_env.num_choices), "episode_seed": self._episode_seed}

    def env_args(self) -> dict:
        return {"env_name": f"remembench/{self.task}-{self.variant}-v0", "type": "remembench",
                "env_kwargs": {"task": self.task, "variant": self.variant, **vars(self.options)}}

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        # robosuite's close frees the MjSim; without it each closed env keeps its MuJoCo arena (~1.4 GB of
        # address space) until a garbage collection, and a process that builds many envs cannot fork
        self.sim_env.close()


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """q and -q are the same rotation; fix the sign (largest component positive) so a gripper pointing
    straight down does not flip between two far-apart encodings from one step to the next."""
    return -q if q[np.argmax(np.abs(q))] < 0 else q


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v
