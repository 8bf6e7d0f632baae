"""Scripted expert base: a state machine over skills whose memory is one explicit field.

A subclass writes ``plan()``, a generator that chains skills and yields actions. What the
expert must remember is stored in ``self.memory`` during the cue window; at a decision step
the plan reads it through ``recall()``. The memoryless expert's ``recall()`` returns a guess
instead (drawn from the task's possible values), so it behaves exactly like the expert except
where memory matters.
"""

from __future__ import annotations

import itertools
from typing import Any, Iterator

import numpy as np

from remembench.experts.skills import Skills


class Expert:
    def __init__(self, env, noise: float = 0.0, memoryless: bool = False, seed: int | None = None):
        if noise < 0 or not np.isfinite(noise):
            raise ValueError(f"noise must be a finite number >= 0, got {noise}")
        self.gym_env = env.unwrapped
        self.env = self.gym_env.sim_env
        self.noise = float(noise)
        self.memoryless = bool(memoryless)
        self.rng = np.random.default_rng(seed)
        self.memory: Any = None
        self.guessed = False
        self.committed = False  # True once an action has depended on the recalled memory
        self._plan: Iterator[np.ndarray] | None = None
        self.skills: Skills | None = None

    # --- public API ---
    def reset(self, obs, info) -> None:
        self.memory = None
        self.guessed = False
        self.committed = False
        self.info = info
        self.skills = Skills(self.env, self.rng, self.noise)
        self._plan = self.plan()
        if np.abs(self.env.base_offset()).max() > 0.01:  # full variants start away: navigate first
            self._plan = itertools.chain(self.skills.drive(), self._plan)

    def act(self, obs, info) -> np.ndarray:
        self.info = info
        try:
            return next(self._plan).astype(np.float32)
        except StopIteration:
            return self.skills.hold().astype(np.float32)

    # --- for subclasses ---
    def plan(self) -> Iterator[np.ndarray]:
        raise NotImplementedError

    def remember(self, value) -> None:
        self.memory = value

    def recall(self, commit: bool = True):
        """The remembered value at a decision step; the memoryless expert guesses instead.

        ``commit``: the action about to be taken depends on the value (from here on observations
        reveal the decision). Plans that only check the value and keep waiting pass False and
        call ``commit()`` when they act on it.
        """
        if self.memoryless:
            self.memory = self.guess()
            self.guessed = True
        if commit:
            self.committed = True
        return self.memory

    def commit(self) -> None:
        self.committed = True

    def guess(self):
        raise NotImplementedError

    @property
    def fixtures(self) -> dict:
        return self.info["privileged"]["fixtures"]

    def obj_pos(self, name: str) -> np.ndarray:
        return np.asarray(self.info["privileged"]["objects"][name][:3], float)
