"""Experts for the object-set tasks: count the items once, carry them one by one, close the container."""

from __future__ import annotations

import numpy as np

from remembench.experts.base import Expert
from remembench.experts.skills import GRIPPER_CLOSED
from remembench.tasks.layout import TOP_Z
from remembench.tasks.object_set import HOME, SOURCE_XY

CARRY_Z = TOP_Z + 0.17


class _ObjectSetExpert(Expert):
    """Memory: how many items are still on the source (counted once, in the cue window)."""

    def plan(self):
        env, sk = self.env, self.skills
        yield from sk.move([SOURCE_XY[0], SOURCE_XY[1], CARRY_Z], tol=0.02)
        for _ in range(4):  # the cue: look at the plate and count
            yield sk.hold()
        self.remember(env.remaining())
        while True:
            if self.memory <= 0:
                break
            names = [n for n in env.items() if env.on_plate(n)]
            target = self.obj_pos(names[0]) if names else np.array([SOURCE_XY[0], SOURCE_XY[1], TOP_Z + 0.02])
            yield from sk.move([target[0], target[1], CARRY_Z], tol=0.02)
            yield from sk.pick(target, CARRY_Z, approach=0.04)
            # side by side in the container, so the next one does not land on top of the last
            inside = env.container.inside_pos(env.sim, 0) + [0, 0.03 - 0.055 * env.moved(), 0]
            yield from sk.move([inside[0], inside[1], CARRY_Z], tol=0.025, max_speed=0.7)  # steady carry
            yield from sk.place([inside[0], inside[1], inside[2] + 0.02], CARRY_Z, release_dz=0.0)
            self.memory -= 1  # one fewer on the plate (counted, not seen: the plate is out of view)
            yield from sk.move(HOME, tol=0.006)
            for _ in range(8):
                yield sk.hold(HOME)
            self.memory = self.recall()
            if self.memory > 0:
                continue
            break
        yield from self.close_container()

    def close_container(self):
        env, sk = self.env, self.skills
        dr = env.container
        h = dr.handle_pos(env.sim, 0)
        sk.gripper = GRIPPER_CLOSED
        front = np.array([h[0] - 0.04, h[1], h[2] + 0.005])
        yield from sk.move([front[0], front[1], CARRY_Z - 0.05], tol=0.02)
        yield from sk.move(front, tol=0.01)
        closed_x = h[0] + dr.opening(env.sim, 0)
        yield from sk.move([closed_x + 0.01, h[1], front[2]], tol=0.004, budget=60,
                           until=lambda: dr.opening(env.sim, 0) < 0.0005)
        yield from sk.move(sk.eef_pos() + [-0.05, 0, 0.03], tol=0.015, budget=20)

    def guess(self):
        # a guess of how many are left, made once: a guessed total count minus the one already moved
        if self.guessed:
            return self.memory
        counts = self.env.COUNTS[self.env.variant]
        return int(self.rng.choice(counts)) - self.env.moved()


class MicrowaveBreadsticksExpert(_ObjectSetExpert):
    pass
