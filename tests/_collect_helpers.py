"""A tiny ReMemBench-shaped gymnasium env and scripted expert for collection tests.

The env follows docs/interfaces.md sections 1-2 (Dict obs with RoboCasa key names, 11-dim
actions, ``info['success']``, ``env.unwrapped.{get_state, model_xml, ep_meta, env_args}``),
but runs in microseconds. Its memory variable is a press count given in the instruction; about
a third of the seeds are unsolvable so that collection must skip failed episodes.
Import paths ``_collect_helpers:make_fake_env`` / ``:make_fake_expert`` work in worker
processes when ``tests/`` is on PYTHONPATH.
"""

from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np

ACTION_DIM = 11


class FakeMemoryEnv(gym.Env):
    """Press the button as many times as the instruction says; success when the count is right."""

    def __init__(self, task: str = "Fake", variant: str = "lite", camera_size: int = 8,
                 render: bool = True, horizon: int | None = None, step_delay: float = 0.0):
        self.task, self.variant = task, variant
        self.camera_size, self.render_images = camera_size, render
        self.horizon = horizon or 40
        self.step_delay = step_delay
        self.action_dim = ACTION_DIM
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        spaces = {
            "robot0_eef_pos": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
            "robot0_gripper_qpos": gym.spaces.Box(-np.inf, np.inf, (2,), np.float32),
            "instruction": gym.spaces.Text(200),
        }
        if render:
            img = gym.spaces.Box(0, 255, (camera_size, camera_size, 3), np.uint8)
            spaces["robot0_agentview_center_image"] = img
            spaces["robot0_eye_in_hand_image"] = img
        self.observation_space = gym.spaces.Dict(spaces)

    # -- the contract's unwrapped methods
    def get_state(self) -> np.ndarray:
        return np.array([self.t, self.presses, *self.pos, self.target], dtype=np.float64)

    def model_xml(self) -> str:
        return f"<mujoco model='fake_{self.task}'><worldbody/></mujoco>"

    def ep_meta(self) -> dict:
        return {"instruction": self.instruction, "target_presses": int(self.target),
                "memory_variable": "presses_remaining", "solvable": bool(self.solvable)}

    def env_args(self) -> dict:
        return {"env_name": f"remembench/{self.task}-{self.variant}-v0", "type": 2,
                "env_kwargs": {"camera_size": self.camera_size, "render": self.render_images,
                               "horizon": self.horizon}}

    # -- gymnasium
    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        rng = np.random.default_rng(seed)
        self.target = int(rng.integers(2, 5))
        self.solvable = bool(rng.random() > 0.35)
        self.instruction = f"press the button {self.target} times"
        self.t, self.presses = 0, 0
        self.pos = rng.uniform(-0.1, 0.1, 3).astype(np.float32)
        self.seed_color = int(rng.integers(0, 200))
        return self._obs(), self._info()

    def step(self, action):
        action = np.asarray(action, dtype=np.float32)
        assert action.shape == (ACTION_DIM,), action.shape
        if self.step_delay:
            time.sleep(self.step_delay)
        self.t += 1
        self.pos = (self.pos + 0.05 * action[:3]).astype(np.float32)
        if action[10] > 0.5:
            self.presses += 1
        success = self.solvable and self.presses == self.target and action[10] <= 0.5
        truncated = self.t >= self.horizon
        return self._obs(), float(success), False, truncated, {**self._info(), "success": success}

    def _obs(self) -> dict:
        obs = {"robot0_eef_pos": self.pos.copy(),
               "robot0_gripper_qpos": np.array([self.presses, -self.presses], np.float32) * 0.01,
               "instruction": self.instruction}
        if self.render_images:
            s = self.camera_size
            view = np.full((s, s, 3), (self.seed_color + self.t) % 256, np.uint8)
            hand = np.full((s, s, 3), (self.presses * 40) % 256, np.uint8)
            view[0, 0] = self.t % 256
            obs["robot0_agentview_center_image"] = view
            obs["robot0_eye_in_hand_image"] = hand
        return obs

    def _info(self) -> dict:
        return {"success": False, "task": self.task, "variant": self.variant,
                "memory_variable": "presses_remaining", "memory_value": self.target - self.presses,
                "cue_window": self.t == 0, "decision_step": False,
                "privileged": {"target": self.target}}


class FakeExpert:
    """Presses on every other step until the remembered count is reached, then waits. Closed loop,
    like the real experts: it counts the presses the env has seen, so it also finishes an episode
    that something else (a DAgger driver) began."""

    def __init__(self, env, noise: float = 0.0, seed: int | None = None):
        self.env = env.unwrapped
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.memory: dict = {}

    def reset(self, obs, info) -> None:
        self.memory = {"target": int(info["privileged"]["target"]), "t": 0}

    def act(self, obs, info) -> np.ndarray:
        action = np.zeros(ACTION_DIM, np.float32)
        action[:3] = self.rng.normal(0.0, 0.1 + self.noise, 3)
        if self.env.presses < self.memory["target"] and self.memory["t"] % 2 == 0:
            action[10] = 1.0
        self.memory["t"] += 1
        return action


def make_fake_env(task: str, variant: str = "lite", **options) -> FakeMemoryEnv:
    # The step delay comes from the environment so a killed-collection test can slow episodes down.
    delay = float(os.environ.get("FAKE_ENV_STEP_DELAY", "0"))
    options.setdefault("camera_size", 8)
    return FakeMemoryEnv(task, variant, step_delay=delay, **options)


def make_fake_expert(env, noise: float = 0.0, seed: int | None = None) -> FakeExpert:
    return FakeExpert(env, noise=noise, seed=seed)


FAKE_FACTORIES = {"env_factory": "_collect_helpers:make_fake_env",
                  "expert_factory": "_collect_helpers:make_fake_expert"}


class LazyExpert(FakeExpert):
    """Never presses: every episode fails, so collection must give up with a clear error."""

    def act(self, obs, info) -> np.ndarray:
        return np.zeros(ACTION_DIM, np.float32)


def make_lazy_expert(env, noise: float = 0.0, seed: int | None = None) -> LazyExpert:
    return LazyExpert(env, noise=noise, seed=seed)


def make_broken_env(task: str, variant: str = "lite", **options):
    raise RuntimeError(f"simulated env construction failure for {task}")


class ShortActionExpert(FakeExpert):
    """Returns 7-dim actions (a fixed-base Panda's) to an 11-dim env: a wiring mistake."""

    def act(self, obs, info) -> np.ndarray:
        return np.zeros(7, np.float32)


def make_short_action_expert(env, noise: float = 0.0, seed: int | None = None) -> ShortActionExpert:
    return ShortActionExpert(env, noise=noise, seed=seed)


def make_growing_camera_env(task: str, variant: str = "lite", **options) -> FakeMemoryEnv:
    """Camera size set by FAKE_ENV_CAMERA (read per construction): an env inconsistent between runs."""
    options["camera_size"] = int(os.environ.get("FAKE_ENV_CAMERA", "8"))
    return FakeMemoryEnv(task, variant, **options)


class FakeDriver:
    """Stands in for a trained policy in DAgger-style collection: it drifts the arm along +x and presses
    the button as often as the instruction says (reading the env, not a memory), every fifth step."""

    def __init__(self, env, driver_args: str | None = None):
        self.env = env.unwrapped
        self.push = float(driver_args or 0.3)

    def reset(self, obs, info) -> None:
        self.t = 0

    def act(self, obs, info) -> np.ndarray:
        action = np.zeros(ACTION_DIM, np.float32)
        action[0] = self.push
        if self.t % 5 == 0 and self.env.presses < self.env.target:
            action[10] = 1.0
        self.t += 1
        return action


def make_fake_driver(env, driver_args: str | None = None) -> FakeDriver:
    return FakeDriver(env, driver_args)


class NaNDriver(FakeDriver):
    def act(self, obs, info) -> np.ndarray:
        return np.full(ACTION_DIM, np.nan, np.float32)


def make_nan_driver(env, driver_args: str | None = None) -> NaNDriver:
    return NaNDriver(env, driver_args)


REPLAN_MARK = 0.5  # action[9] of a re-planned FakeExpert: tells the test which plan labelled a step


class ReplanningFakeExpert(FakeExpert):
    """A FakeExpert that can take an episode over (``REPLANS``): after ``replan`` it marks its actions."""

    REPLANS = True

    def reset(self, obs, info) -> None:
        super().reset(obs, info)
        self.replanned_at: int | None = None

    def replan(self, obs, info) -> None:
        assert self.replanned_at is None, "replan is called once, at the handover"
        self.replanned_at = self.env.t

    def act(self, obs, info) -> np.ndarray:
        action = super().act(obs, info)
        if self.replanned_at is not None:
            action[9] = REPLAN_MARK
        return action


def make_replanning_expert(env, noise: float = 0.0, seed: int | None = None) -> ReplanningFakeExpert:
    return ReplanningFakeExpert(env, noise=noise, seed=seed)
