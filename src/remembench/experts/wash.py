"""Experts for the object-associative tasks: fruit to the sink, wash, back to where it came from."""

from __future__ import annotations

import numpy as np

from remembench.experts.base import Expert
from remembench.experts.skills import GRIPPER_OPEN
from remembench.tasks.associative import WASH_STEPS
from remembench.tasks.layout import TOP_Z

CARRY_Z = TOP_Z + 0.13  # above the counter and the saucer rims (ROBOSUITE-NOTES: go via high waypoints)


class _WashExpert(Expert):
    def wash(self, regrasp: bool):
        """Wash the fruit under the running water, then lift it out.

        regrasp=False: hold it in the water all along. regrasp=True: set it down in the basin and
        grasp it again once washed; the fresh grasp erases what the first one's posture tells about
        where the fruit was picked up (held all along, a probe on WashAndReturnToOriginalSpot's
        decision frames found its start spot: 0.75 accuracy against a 0.44 threshold). Where the
        grasp tells nothing (two saucers, symmetric), holding is kept: the re-grasp from the basin
        floor was where most closed-loop policy episodes broke."""
        env, sk = self.env, self.skills
        sink = env.sink
        half_h = env.object_kinds[env.fruit].half_height
        if not regrasp:
            under_tap = np.array([sink.center[0] - 0.03, sink.center[1], sink.bottom_z + half_h + 0.03])
            yield from sk.move([under_tap[0], under_tap[1], CARRY_Z], tol=0.015)
            yield from sk.move(under_tap, tol=0.01, max_speed=0.5)
            while env.washed_steps < WASH_STEPS:
                yield sk.hold(under_tap)
            yield from sk.move([under_tap[0], under_tap[1], CARRY_Z], tol=0.015)
            return
        drop = np.array([sink.center[0] - 0.03, sink.center[1], sink.bottom_z + half_h])
        yield from sk.move([drop[0], drop[1], CARRY_Z], tol=0.015)
        yield from sk.move(drop + [0, 0, 0.015], tol=0.008, max_speed=0.5)
        yield from sk.set_gripper(GRIPPER_OPEN, steps=6)
        above = drop + [0, 0, 0.05]
        yield from sk.move(above, tol=0.01)
        while env.washed_steps < WASH_STEPS:  # the fruit sits under the running water
            yield sk.hold(above)
        yield from sk.pick(self.obj_pos(env.fruit), CARRY_Z, approach=0.04)

    def return_to(self, xy):
        env, sk = self.env, self.skills
        half_h = self.env.object_kinds[env.fruit].half_height
        yield from sk.place([xy[0], xy[1], self.surface_z + half_h], CARRY_Z, release_dz=0.01)
        yield from sk.move([xy[0], xy[1], CARRY_Z + 0.05], tol=0.02)


class WashAndReturnToContainerExpert(_WashExpert):
    """Memory: which saucer the fruit was on."""

    surface_z = TOP_Z + 0.006

    def plan(self):
        env, sk = self.env, self.skills
        self.remember(env.on_saucer())  # cue: the fruit sits on one of the saucers
        yield from sk.pick(self.obj_pos(env.fruit), CARRY_Z)
        yield from self.wash(regrasp=False)
        yield from sk.move([env.sink.center[0] - 0.03, env.sink.center[1], CARRY_Z], tol=0.02)
        while not env.decision_step():  # wait for the washed flag (fruit lifted out already)
            yield sk.hold()
        saucer = self.recall()
        yield from self.return_to(env.saucers[saucer].pos[:2])

    def guess(self):
        return int(self.rng.integers(self.env.num_choices))


class WashAndReturnToOriginalSpotExpert(_WashExpert):
    """Memory: the fruit's starting position on the counter."""

    surface_z = TOP_Z

    def plan(self):
        env, sk = self.env, self.skills
        self.remember(self.obj_pos(env.fruit)[:2].copy())
        yield from sk.pick(self.obj_pos(env.fruit), CARRY_Z)
        yield from self.wash(regrasp=True)
        yield from sk.move([env.sink.center[0] - 0.03, env.sink.center[1], CARRY_Z], tol=0.02)
        while not env.decision_step():
            yield sk.hold()
        xy = self.recall()
        yield from self.return_to(xy)

    def guess(self):
        spots = self.env.SPOTS[self.env.variant]
        return np.array(spots[int(self.rng.integers(len(spots)))], float)
