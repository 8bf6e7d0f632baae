"""Scripted expert base: a state machine over skills whose memory is one explicit field.

A subclass writes ``plan()``, a generator that chains skills and yields actions. What the
expert must remember is stored in ``self.memory`` during the cue window; at a decision step
the plan reads it through ``recall()``. The memoryless expert's ``recall()`` returns a guess
instead (drawn from the task's possible values), so it behaves exactly like the expert except
where memory matters.

Experts with ``REPLANS = True`` can also take over an episode someone else began (DAgger-style
collection, ``remembench collect --driver ... --replan``): ``replan()`` drops the running plan and
``plan_from_scene()`` continues from the scene as it is, skipping what is already done.
"""

from __future__ import annotations

import itertools
from typing import Any, Iterator

import numpy as np

from remembench.experts.skills import Skills


class Expert:
    REPLANS = False  # True where plan_from_scene() is written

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
        self.upright = self.skills.target_rot.copy()  # the start orientation (fingers down)
        self._plan = self.plan()
        if np.abs(self.env.base_offset()).max() > 0.01:  # full variants start away: navigate first
            self._plan = itertools.chain(self.skills.drive(), self._plan)

    def act(self, obs, info) -> np.ndarray:
        self.info = info
        try:
            return next(self._plan).astype(np.float32)
        except StopIteration:
            return self.skills.hold().astype(np.float32)

    def replan(self, obs, info) -> None:
        """Take the episode over from whatever state it is in: the next ``act`` continues from the
        scene (which drawers are open, what is held, what is already in place), not from the plan
        that ran beside the other agent. The expert's memory is set from the scene's truth."""
        if not self.REPLANS:
            raise NotImplementedError(f"{type(self).__name__} cannot re-plan from the scene (REPLANS is False)")
        self.info = info
        sk = self.skills
        self._plan = self.plan_from_scene()
        base = self.env.base_offset()
        if np.abs(base).max() > 0.01:  # the base was driven away: raise the arm, drive back to the work pose
            p = sk.eef_pos()
            lift = sk.move([p[0], p[1], max(p[2], self.SAFE_Z)], tol=0.03, budget=40)
            self._plan = itertools.chain(lift, sk.drive(), self._plan)

    # --- for subclasses ---
    SAFE_Z = 1.0  # a height at which the arm clears every fixture (subclasses refine it)

    def plan(self) -> Iterator[np.ndarray]:
        raise NotImplementedError

    def plan_from_scene(self) -> Iterator[np.ndarray]:
        """The rest of the task from the current scene (for REPLANS experts)."""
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
