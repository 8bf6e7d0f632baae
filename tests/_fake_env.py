"""A tiny memory task for testing the evaluator without a simulator.

A cue in {-1, +1} is visible at the first step only; at step ``decide_at`` the first action
component must have the cue's sign. ``crash_marker``: the worker process dies once at the
first step of seed ``crash_seed`` (the marker file records that it happened).
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class CueEnv(gym.Env):
    def __init__(self, camera_size: int = 8, decide_at: int = 4, crash_seed: int | None = None,
                 crash_marker: str | None = None):
        self.decide_at, self.size = decide_at, camera_size
        self.crash_seed, self.crash_marker = crash_seed, crash_marker
        self.observation_space = spaces.Dict({
            "robot0_proprio": spaces.Box(-np.inf, np.inf, (2,), np.float32),
            "robot0_agentview_center_image": spaces.Box(0, 255, (camera_size, camera_size, 3), np.uint8),
        })
        self.action_space = spaces.Box(-1, 1, (3,), np.float32)

    def _obs(self):
        cue = self.cue if self.t == 0 else 0.0
        img = np.full((self.size, self.size, 3), 127 + int(cue * 100), np.uint8)
        return {"robot0_proprio": np.array([cue, self.t], np.float32), "robot0_agentview_center_image": img}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.seed_used = seed
        self.cue = float(self.np_random.choice([-1.0, 1.0]))
        self.t = 0
        return self._obs(), {"success": False, "memory_value": self.cue}

    def step(self, action):
        if (self.crash_seed is not None and self.seed_used == self.crash_seed and self.crash_marker
                and not os.path.exists(self.crash_marker)):
            open(self.crash_marker, "w").close()
            os._exit(3)  # die like a crashing simulator
        self.t += 1
        success = self.t == self.decide_at and np.sign(action[0]) == self.cue
        done = self.t >= self.decide_at
        # the next action is the cue-dependent choice: the evaluator's "reached decision"
        info = {"success": bool(success), "memory_value": self.cue, "memory_needed": self.t == self.decide_at - 1,
                "memory_error": bool(done and not success)}  # at the decision, the wrong sign
        return self._obs(), float(success), bool(done), False, info


gym.register("remembench/FakeCue-lite-v0", entry_point=CueEnv)
