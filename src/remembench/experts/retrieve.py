"""Experts for the spatial tasks: remember which drawer holds the item, close all, reopen the right one."""

from __future__ import annotations

import numpy as np

from remembench.experts.base import Expert
from remembench.experts.skills import GRIPPER_CLOSED, GRIPPER_OPEN
from remembench.tasks.layout import TOP_Z

CARRY_Z = TOP_Z + 0.17  # above the drawer unit's top (0.105 m high)
DECISION_PAUSE = 12  # a short still look at the closed drawers before acting on the memory
SHUT = 0.002  # a drawer pulled out less than this (m) needs no closing when re-planning


class _DrawerExpert(Expert):
    REPLANS = True
    SAFE_Z = CARRY_Z

    def close_drawer(self, i: int):
        """Push drawer i shut by its handle."""
        env, sk = self.env, self.skills
        dr = env.drawers
        h = dr.handle_pos(env.sim, i)
        sk.gripper = GRIPPER_CLOSED
        front = np.array([h[0] - 0.04, h[1], h[2] + 0.005])
        yield from sk.move([front[0], front[1], CARRY_Z - 0.05], tol=0.02)
        yield from sk.move(front, tol=0.01)
        closed_x = h[0] + dr.opening(env.sim, i)
        # all the way to the stop, so every drawer front ends in the same place whatever is inside
        yield from sk.move([closed_x + 0.01, h[1], front[2]], tol=0.004, budget=50,
                           until=lambda: dr.opening(env.sim, i) < 0.0005)
        yield from sk.move(sk.eef_pos() + [-0.05, 0, 0.0], tol=0.015, budget=20)

    def open_drawer(self, i: int):
        """Hook the closed fingers behind the handle bar and pull."""
        env, sk = self.env, self.skills
        dr = env.drawers
        h = dr.handle_pos(env.sim, i)
        sk.gripper = GRIPPER_CLOSED
        gap = np.array([h[0] + 0.027, h[1], h[2]])  # between the bar and the drawer front
        yield from sk.move([gap[0], gap[1], CARRY_Z - 0.04], tol=0.015)
        yield from sk.move(gap + [0, 0, 0.005], tol=0.006, max_speed=0.5)
        yield from sk.move(gap + [-env.OPEN - 0.02, 0, 0.005], tol=0.01, budget=60, max_speed=0.5,
                           until=lambda: dr.opening(env.sim, i) > env.OPEN - 0.008)
        yield from sk.move(sk.eef_pos() + [0, 0, 0.06], tol=0.02)

    def close_all(self, skip_closed: bool = False):
        # always the same order, so the arm ends in the same pose whatever the memory value
        for i in range(self.env.drawers.num_drawers):
            if not (skip_closed and self.env.drawers.opening(self.env.sim, i) < SHUT):
                yield from self.close_drawer(i)
        env = self.env
        yield from self.skills.move([0.50, 0.13, CARRY_Z - 0.05], tol=0.01)  # park: the same pose every time
        while env.closed_at is None or env.t - env.closed_at < env.hold_steps + 2:  # full: the stated wait
            yield self.skills.hold()

    def guess(self):
        return int(self.rng.integers(self.env.num_choices))

    def recall_and_open(self):
        """Remember the item's drawer, close every drawer, wait for the decision step, then open
        the drawer memory says (a guess for the memoryless expert). Returns that drawer."""
        self.remember(self.env.item_drawer(self.env.item))
        yield from self.close_all()
        while not self.env.decision_step():
            yield self.skills.hold()
        for _ in range(DECISION_PAUSE):
            yield self.skills.hold()
        drawer = self.recall()
        yield from self.open_drawer(drawer)
        return drawer

    def plan_from_scene(self):
        """Take over mid-episode: lift clear, close what is open (before the drawers were all shut once:
        all of them, then wait for the decision; after: the wrong ones), open the item's drawer if it is
        not open, and finish the task (``fetch``)."""
        env, sk = self.env, self.skills
        holding = env.gripper_holding(env.item)
        seen_in = env.item_drawer(env.item)
        self.remember(env.spec.params["drawer"] if seen_in is None else seen_in)
        sk.gripper = GRIPPER_CLOSED if holding else GRIPPER_OPEN
        sk.target_rot = self.upright.copy()
        p = sk.eef_pos()
        if p[2] < CARRY_Z - 0.02:  # straight up first: the drawers slide in x, so nothing is above the hand
            yield from sk.move([p[0], p[1], CARRY_Z], tol=0.02, budget=40)
        front = env.drawers.center[0] - env.drawers.inner_depth / 2 - 0.06
        if sk.eef_pos()[0] > front:  # over the drawer unit: come forward before going down anywhere
            yield from sk.move([front - 0.02, sk.eef_pos()[1], CARRY_Z], tol=0.02, budget=40)
        if not holding:
            if env.closed_at is None:  # the drawers have not all been shut yet: that comes first
                yield from self.close_all(skip_closed=True)
                while not env.decision_step():
                    yield sk.hold()
                for _ in range(DECISION_PAUSE):
                    yield sk.hold()
            else:
                for i in range(env.drawers.num_drawers):
                    if i != self.memory and env.drawers.opening(env.sim, i) > SHUT:
                        yield from self.close_drawer(i)
                while env.all_closed() and env.t - env.closed_at < env.hold_steps + 2:  # full: the stated wait
                    yield sk.hold()
            drawer = self.recall()
            if env.drawers.opening(env.sim, drawer) < env.OPEN - 0.02:
                yield from self.open_drawer(drawer)
        yield from self.fetch(self.memory, holding)

    def plan(self):
        drawer = yield from self.recall_and_open()
        yield from self.fetch(drawer)

    def fetch(self, drawer: int, holding: bool = False):
        """Take the item out of ``drawer`` (already held: carry on) and finish the task."""
        raise NotImplementedError

    def pick_from(self, drawer: int, names):
        """Pick the first of ``names`` lying in ``drawer`` (its middle if none: the memoryless expert may find it empty)."""
        env = self.env
        inside = [n for n in names if env.drawers.contains(env.sim, drawer, self.obj_pos(n))]
        target = self.obj_pos(inside[0]) if inside else env.drawers.inside_pos(env.sim, drawer) + [0, 0, 0.02]
        yield from self.skills.pick(target, CARRY_Z)


class RetrieveFruitExpert(_DrawerExpert):
    """Memory: the drawer the fruit was seen in."""

    def fetch(self, drawer: int, holding: bool = False):
        env, sk = self.env, self.skills
        if not holding:
            yield from self.pick_from(drawer, [env.item])
        s = env.sink
        yield from sk.move([s.center[0], s.center[1], CARRY_Z], tol=0.02)
        # the hand is wider than the small sink: let go just below the counter top, the item drops in
        yield from sk.place([s.center[0], s.center[1], TOP_Z - 0.02], CARRY_Z, release_dz=0.0)


class RetrieveOilExpert(_DrawerExpert):
    """Memory: the drawer that holds the named bottle."""

    def fetch(self, drawer: int, holding: bool = False):
        env, sk = self.env, self.skills
        if not holding:  # take out whatever lies in that drawer: the memoryless expert may bring the wrong bottle
            yield from self.pick_from(drawer, list(env.objects))
        for _ in range(10):
            yield sk.hold()
