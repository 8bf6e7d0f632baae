"""The robosuite environment every ReMemBench task derives from.

It follows robosuite's environment structure (_load_model, _setup_references,
_setup_observables, _reset_internal, _check_success) on PandaOmron with the BASIC composite
controller (RoboCasa's 11-dim action space). The model is compiled once per environment and
every episode is a soft reset: per-episode variation (object poses and colours, fixture
positions) is applied again on each reset from a seeded generator, so the same seed gives the
same scene and the same frames.

A task subclass provides:
  build_scene()          add fixtures (self.add_fixture) and objects (self.add_object)
  sample_episode(rng)    draw this episode's parameters -> EpisodeSpec
  apply_episode(spec)    put the scene into the episode's initial state
  task_step()            per-control-step bookkeeping (timers, washed flags)
  is_success()           the success rule
  cue_window() / decision_step()   where the memory variable is visible / needed-but-hidden
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from robosuite.controllers import load_composite_controller_config
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import EmptyArena
from robosuite.models.tasks import ManipulationTask

from remembench.kitchen.cameras import add_agentview_camera, project_points
from remembench.kitchen.fixtures import Fixture
from remembench.kitchen.objects import ObjectKind, lying_quat, make_object
from remembench.kitchen.rendering import lowpoly_robot_xml

CONTROL_FREQ = 20
# 5 ms physics steps (robosuite uses 2 ms): 10 substeps per control step, 2.5x fewer the controller and physics calls per control step,
# which is most of the cost; grasps and lever contacts stay stable at this step.
SIM_TIMESTEP = 0.005
BASE_JOINTS = ("mobilebase0_joint_mobile_forward", "mobilebase0_joint_mobile_side")
PARK_POS = np.array([-2.2, 2.4, 0.05])  # where unused pooled objects wait, out of every camera's view


@dataclass
class EpisodeSpec:
    """What one episode is: the instruction, its parameters and the value to be remembered."""

    instruction: str
    params: dict
    memory_value: Any
    memory_class: int  # memory value as one of num_choices classes (for certificates)
    extra: dict = field(default_factory=dict)


class KitchenTaskEnv(ManipulationEnv):
    TASK: ClassVar[str] = ""
    CATEGORY: ClassVar[str] = ""
    MEMORY_VARIABLE: ClassVar[str] = ""
    # milestones that mark the memory-dependent choice made wrongly (info["memory_error"]), in groups whose
    # flags exclude each other within one trial (so counts of them bound how many trials erred)
    MEMORY_ERRORS: ClassVar[tuple[tuple[str, ...], ...]] = ()
    HORIZONS: ClassVar[dict[str, int]] = {"lite": 400, "full": 1200}
    DESCRIPTION: ClassVar[str] = ""
    # Full variants start the base away from its work pose, so every full episode begins by
    # driving there (lite variants start parked and never drive; same action space in both).
    FULL_START_X: ClassVar[tuple[float, float]] = (-0.40, -0.20)  # metres behind the work pose
    FULL_START_Y: ClassVar[tuple[float, float]] = (0.45, 0.80)  # metres to one side
    FULL_START_SIDES: ClassVar[tuple[float, ...]] = (-1.0, 1.0)  # which sides (+1: left), drawn per episode

    def __init__(self, variant: str = "lite", horizon: int | None = None):
        if variant not in self.HORIZONS:
            raise ValueError(f"{self.TASK}: unknown variant {variant!r}; choose one of {sorted(self.HORIZONS)}")
        self.variant = variant
        self.task_horizon = int(horizon) if horizon is not None else self.HORIZONS[variant]
        self.fixtures: dict[str, Fixture] = {}
        self.objects: dict[str, Any] = {}
        self.object_kinds: dict[str, ObjectKind] = {}
        self.episode_rng = np.random.default_rng(0)
        self.forced_memory: Any = None
        self.spec: EpisodeSpec | None = None
        self.t = 0
        self.model_xml_string = ""
        controller = load_composite_controller_config(controller="BASIC", robot="PandaOmron")
        super().__init__(
            robots="PandaOmron", controller_configs=controller, initialization_noise=None,
            use_camera_obs=False, has_renderer=False, has_offscreen_renderer=False,
            control_freq=CONTROL_FREQ, horizon=self.task_horizon, ignore_done=True, hard_reset=False,
            lite_physics=True, camera_names=[], camera_heights=[], camera_widths=[], camera_depths=False,
            renderer="mujoco")

    # ----- scene construction (robosuite hooks) -----
    def add_fixture(self, fixture: Fixture) -> Fixture:
        if fixture.name in self.fixtures:
            raise ValueError(f"fixture {fixture.name!r} added twice")
        self.fixtures[fixture.name] = fixture
        return fixture

    def add_object(self, name: str, k: ObjectKind, density: float = 600.0):
        obj = make_object(name, k, density)
        self.objects[name] = obj
        self.object_kinds[name] = k
        return obj

    def build_scene(self) -> None:
        raise NotImplementedError

    def _load_model(self):
        super()._load_model()
        self.robots[0].robot_model.set_base_xpos([0.0, 0.0, 0.0])
        arena = EmptyArena()
        arena.set_origin([0, 0, 0])
        self.fixtures, self.objects, self.object_kinds = {}, {}, {}
        self.build_scene()
        for fx in self.fixtures.values():
            fx.build(arena.worldbody)
        self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots],
                                      mujoco_objects=list(self.objects.values()))
        add_agentview_camera(self.model.worldbody)

    def initialize_time(self, control_freq):
        super().initialize_time(control_freq)
        self.model_timestep = SIM_TIMESTEP

    def _update_observables(self, force=False):
        # robosuite refreshes every observable at every physics substep; only the last one is ever read
        if force:
            super()._update_observables(force=True)

    def _initialize_sim(self, xml_string=None):
        xml = lowpoly_robot_xml(xml_string if xml_string else self.model.get_xml())
        root = ET.fromstring(xml)
        root.find("option").set("timestep", str(SIM_TIMESTEP))
        xml = ET.tostring(root, encoding="unicode")
        self.model_xml_string = xml
        super()._initialize_sim(xml_string=xml)

    def _setup_references(self):
        super()._setup_references()
        for fx in self.fixtures.values():
            fx.bind(self.sim)
        self.obj_body_id = {n: self.sim.model.body_name2id(o.root_body) for n, o in self.objects.items()}

    def _setup_observables(self):
        # proprio only: robosuite's robot observables; images come from the fast renderer
        return super()._setup_observables()

    # ----- episodes -----
    def sample_episode(self, rng: np.random.Generator) -> EpisodeSpec:
        raise NotImplementedError

    def apply_episode(self, spec: EpisodeSpec) -> None:
        raise NotImplementedError

    def _reset_internal(self):
        super()._reset_internal()
        self.t = 0
        for name in self.objects:
            self.park_object(name)
        self.spec = self.sample_episode(self.episode_rng)
        self.apply_episode(self.spec)
        self.spec.params["base_start"] = self.place_base(self.episode_rng)
        self.sim.forward()
        self.update_fixture_visuals()
        self.reached = dict.fromkeys(self.milestones(), False)
        self._update_milestones()

    def place_base(self, rng: np.random.Generator) -> list[float]:
        """Set the base's start offset from the work pose (x forward, y left; zero in lite variants).
        Drawn after the episode's parameters, so adding it left every lite episode unchanged."""
        if self.variant != "full":
            return [0.0, 0.0]
        x = float(rng.uniform(*self.FULL_START_X))
        y = float(rng.choice(self.FULL_START_SIDES) * rng.uniform(*self.FULL_START_Y))
        for joint, value in zip(BASE_JOINTS, (x, y)):
            self.sim.data.set_joint_qpos(joint, value)
            self.sim.data.set_joint_qvel(joint, 0.0)
        return [x, y]

    def base_offset(self) -> np.ndarray:
        """The base's (x, y) from its work pose: the forward and side joints (the base never yaws here)."""
        return np.array([self.sim.data.get_joint_qpos(j) for j in BASE_JOINTS], dtype=float)

    # ----- per step -----
    def _post_action(self, action):
        self.t += 1
        for fx in self.fixtures.values():
            if hasattr(fx, "update"):  # mechanisms (a microwave's latch) act once per control step
                fx.update(self.sim)
        self.task_step()
        self._update_milestones()
        self.update_fixture_visuals()
        return super()._post_action(action)

    def task_step(self) -> None:
        pass

    def update_fixture_visuals(self) -> None:
        for fx in self.fixtures.values():
            if hasattr(fx, "update_visuals"):
                fx.update_visuals(self.sim)

    def reward(self, action=None):
        return float(self._check_success())

    def _check_success(self):
        return bool(self.is_success())

    def is_success(self) -> bool:
        raise NotImplementedError

    def cue_window(self) -> bool:
        raise NotImplementedError

    def decision_step(self) -> bool:
        raise NotImplementedError

    def memory_needed(self) -> bool:
        """A looser decision_step for analysing any agent's progress (info["memory_needed"]): the
        episode is at the memory-dependent choice. decision_step() can wait for the expert's own
        pauses (arm at rest), which a learned policy need not make; tasks override this when so."""
        return self.decision_step()

    # ----- progress milestones (analysis only, never part of success) -----
    def milestones(self) -> dict[str, bool]:
        """Named stages of an episode in task order, each a predicate on this step's state. The env
        latches them (``self.reached``, info["milestones"]: which the episode has reached so far), so
        an evaluation can say where a failed trial stopped and whether its memory-dependent choice
        was right ("..._right" / "..._wrong" flags) or its manipulation failed. Every flag is false
        at reset. Latched per step: ``set_state`` does not restore them."""
        return {}

    def memory_error(self) -> bool:
        """The episode has made its memory-dependent choice wrongly (a latched MEMORY_ERRORS milestone):
        the wrong drawer, saucer or spot, a timer early or late, a door shut too early or a reach for
        one more item. Analysis only, like the milestones."""
        return any(self.reached.get(flag, False) for group in self.MEMORY_ERRORS for flag in group)

    def _update_milestones(self) -> None:
        for name, now in self.milestones().items():
            self.reached[name] = self.reached.get(name, False) or bool(now)

    @property
    def num_choices(self) -> int:
        """K, the number of values the memory variable can take (chance is 1/K unless chance_level says otherwise)."""
        raise NotImplementedError

    def chance_level(self) -> float:
        return 1.0 / self.num_choices

    def memory_now(self):
        """The memory variable's current value (info["memory_value"])."""
        return self.spec.memory_value

    def memory_class_now(self) -> int | None:
        """The memory value as a class in [0, K) at this step, for the decision-observation check."""
        return self.spec.memory_class

    # ----- helpers for subclasses -----
    def object_pos(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.obj_body_id[name]])

    def object_quat(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xquat[self.obj_body_id[name]])

    def place_object(self, name: str, xy, z_surface: float, yaw: float = 0.0) -> None:
        k = self.object_kinds[name]
        base = lying_quat(k.shape)
        q_yaw = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        quat = _quat_mul(q_yaw, base)
        pos = np.array([xy[0], xy[1], z_surface + k.half_height + 0.001])
        self.sim.data.set_joint_qpos(self.objects[name].joints[0], np.concatenate([pos, quat]))
        self.sim.data.set_joint_qvel(self.objects[name].joints[0], np.zeros(6))

    def park_object(self, name: str) -> None:
        i = list(self.objects).index(name)
        self.place_object(name, PARK_POS[:2] + np.array([0.15 * i, 0.0]), 0.0)

    def fixture_states(self) -> dict:
        out = {}
        for fx in self.fixtures.values():
            out.update(fx.state(self.sim))
        return out

    def privileged(self) -> dict:
        poses = {n: np.concatenate([self.object_pos(n), self.object_quat(n)]) for n in self.objects}
        return {"objects": poses, "fixtures": self.fixture_states()}

    def object_coords(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """Every object's centre in ``camera``'s image: (M, 2) normalised pixel coordinates and (M,) visible."""
        points = np.stack([self.object_pos(n) for n in self.objects]) if self.objects else np.zeros((0, 3))
        return project_points(self.sim, camera, points)

    def gripper_holding(self, name: str) -> bool:
        gripper = self.robots[0].gripper["right"]
        return bool(self._check_grasp(gripper=gripper, object_geoms=self.objects[name]))

    def set_body_pos(self, body: str, pos) -> None:
        """Move a static fixture body at reset (a runtime model edit, applied again every reset)."""
        self.sim.model.body_pos[self.sim.model.body_name2id(body)] = pos


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
