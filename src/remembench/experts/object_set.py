"""Experts for the object-set tasks: count the items once, carry them one by one, close the container."""

from __future__ import annotations

import numpy as np

from remembench.experts.base import Expert
from remembench.experts.skills import GRIPPER_CLOSED, GRIPPER_OPEN
from remembench.tasks.layout import TOP_Z
from remembench.tasks.object_set import CLOSED, HOME

CARRY_Z = TOP_Z + 0.17
IN_FRONT = 0.09  # the hand lines up this far in front of the container before going in
INSIDE_LIFT = 0.03  # carry height inside, above the put-down height (the wrist stays under the roof)
DECISION_PAUSE = 8  # a still look from home before acting on the memory
PUSH_RADIUS = 0.15  # where on the door the fingers push, from the hinge
PUSH_CLEAR = 0.03  # finger centre to door face while pushing
PUSH_BELOW_TOP = 0.025  # fingertips this far below the door's top edge: the hand itself passes over the door


class _ObjectSetExpert(Expert):
    """Memory: how many items are still at the source (counted once, in the cue window)."""

    REPLANS = True
    SAFE_Z = CARRY_Z

    def plan(self):
        env, sk = self.env, self.skills
        src = env.SOURCE
        yield from sk.move([src[0], src[1], CARRY_Z], tol=0.02)
        for _ in range(4):  # the cue: look at the source and count
            yield sk.hold()
        self.remember(env.remaining())
        while self.memory > 0:
            yield from self.carry_one()
            self.memory -= 1  # one fewer at the source (counted, not seen: the source is out of view)
            yield from self.rest_at_home()
            self.memory = self.recall()
        yield from self.close_door()

    def carry_one(self):
        """Pick one item from the source (retrying a slipped grasp) and put it in the next free slot."""
        env, sk = self.env, self.skills
        src = env.SOURCE
        names = [n for n in env.items() if env.at_source(n)]
        if names:
            target = self.obj_pos(names[0])
        else:  # a wrong guess: reach for where an item would be (this fails the episode)
            target = np.array([src[0], src[1], TOP_Z + 0.02])
        pick_base = env.PICK_BASE_OFFSET[env.variant]
        if any(pick_base):  # drive closer to the source, arm raised out of the way
            yield from sk.move(HOME, tol=0.02)
            yield from sk.drive(pick_base)
        for _ in range(3):  # the source is in view while picking: a slipped grasp is seen and retried
            yield from sk.move([target[0], target[1], CARRY_Z], tol=0.02)
            yield from sk.pick(target, CARRY_Z, approach=0.04)
            names = [n for n in env.items() if env.at_source(n)]
            if self.holding() or not names:
                break
            target = self.obj_pos(names[0])
        if any(pick_base):
            yield from sk.drive()
        yield from self.put_inside(env.moved())

    def rest_at_home(self):
        env, sk = self.env, self.skills
        yield from sk.move(HOME, tol=0.006)
        for _ in range(40):  # come to rest at home: the decision
            if env.decision_step():
                break
            yield sk.hold(HOME)
        for _ in range(DECISION_PAUSE):
            yield sk.hold(HOME)

    def plan_from_scene(self):
        """Take over mid-episode: a hand inside the container puts down what it holds and backs out the
        front; then carry what is held, and whatever is still at the source, inside; then close the door."""
        env, sk = self.env, self.skills
        box = env.container
        holding = self.holding()
        sk.gripper = GRIPPER_CLOSED if holding else GRIPPER_OPEN
        p = sk.eef_pos()
        if box.contains(p):
            sk.target_rot = sk.eef_rot()  # turn nothing inside: the hand has a few cm to spare
            if holding:
                z_put = env.floor_z + self.held_half_height() + 0.004
                yield from sk.move([p[0], p[1], z_put], tol=0.006, budget=30, max_speed=0.3)
                yield from sk.set_gripper(GRIPPER_OPEN, steps=8)
            front = box.front_point(box.to_local(p)[1], IN_FRONT)
            yield from self.move_straight([front[0], front[1], sk.eef_pos()[2] + 0.01], final_tol=0.02)
            sk.target_rot = self.upright.copy()
        elif p[2] < CARRY_Z - 0.06:
            yield from sk.move([p[0], p[1], CARRY_Z - 0.04], tol=0.02, budget=40)
        self.remember(env.remaining())
        while True:
            if self.holding():  # from where the hand is (under way to the container, perhaps)
                near = env.near_source(sk.eef_pos(), env.SOURCE_RADIUS + 0.1)
                yield from self.put_inside(env.moved(), from_source=near)
            elif env.remaining() > 0:
                yield from self.carry_one()
            else:
                break
            self.remember(env.remaining())
            yield from self.rest_at_home()
        yield from self.close_door()

    def put_inside(self, k: int, from_source: bool = True):
        """Carry the held item in through the open front to slot k, put it down, back out
        (``from_source``: the hand starts at the source, in its far corner)."""
        env, sk = self.env, self.skills
        box = env.container
        y_local = env.slot_local(k)[1]
        xy = box.inside_point(*env.slot_local(k))
        z_put = env.floor_z + self.held_half_height() + 0.004
        z_in = z_put + INSIDE_LIFT
        front = box.front_point(y_local, IN_FRONT)
        # out of the far corner of the source first (the arm is stretched there), then turn the hand square to the
        # container (it is 21 cm wide across the fingers) while carrying
        if from_source:
            yield from sk.move([0.52, 0.25, CARRY_Z - 0.04], tol=0.04, max_speed=0.8)
        upright = sk.target_rot.copy()
        c, s = np.cos(box.yaw), np.sin(box.yaw)
        sk.target_rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ upright
        yield from sk.move([front[0], front[1], z_in + 0.03], tol=0.02, max_speed=0.8)  # steady carry, down on the way
        yield from sk.move([front[0], front[1], z_in], tol=0.01, max_speed=0.6)
        yield from self.move_straight([xy[0], xy[1], z_in])  # in through the front: a few cm to spare each side
        yield from sk.move([xy[0], xy[1], z_put], tol=0.006, max_speed=0.3)
        yield from sk.set_gripper(GRIPPER_OPEN, steps=8)
        yield from sk.move([xy[0], xy[1], z_in], tol=0.01, max_speed=0.5)
        yield from self.move_straight([front[0], front[1], z_in], final_tol=0.02)
        sk.target_rot = upright

    def move_straight(self, target, step: float = 0.025, final_tol: float = 0.01):
        """Go to ``target`` along the straight line, through waypoints (one long OSC move bows sideways)."""
        sk = self.skills
        start, target = sk.eef_pos(), np.asarray(target, float)
        n = max(1, int(np.ceil(np.linalg.norm(target - start) / step)))
        for k in range(1, n + 1):
            last = k == n
            yield from sk.move(start + (target - start) * k / n, tol=final_tol if last else 0.012, budget=40 if last else 12,
                               max_speed=0.5)

    def holding(self) -> bool:
        return any(self.env.gripper_holding(n) for n in self.env.items())

    def held_half_height(self) -> float:
        env = self.env
        held = [n for n in env.items() if env.gripper_holding(n)]
        return env.object_kinds[held[0]].half_height if held else 0.02

    def close_door(self):
        """Come over the open door to its outer face and push it shut along its arc."""
        env, sk = self.env, self.skills
        box = env.container
        sk.gripper = GRIPPER_CLOSED
        close_base = env.CLOSE_BASE_OFFSET[env.variant]
        if any(close_base):
            yield from sk.drive(close_base)
        z = box.top_z + box.height - PUSH_BELOW_TOP
        a0 = box.door_angle(env.sim, 0)
        start = box.push_point(0, a0, PUSH_RADIUS, PUSH_CLEAR + 0.02)
        yield from sk.move([sk.eef_pos()[0], sk.eef_pos()[1], z + 0.06], tol=0.02)
        yield from sk.move([start[0], start[1], z + 0.06], tol=0.015)
        yield from sk.move([start[0], start[1], z], tol=0.01, max_speed=0.5)
        for a in np.linspace(a0, -0.08, 12):
            p = box.push_point(0, max(a, -0.08), PUSH_RADIUS, PUSH_CLEAR - 0.01)
            yield from sk.move([p[0], p[1], z], tol=0.012, budget=12, max_speed=0.5)
        for _ in range(30):
            if box.door_angle(env.sim, 0) < CLOSED / 2:
                break
            yield sk.hold()
        yield from sk.move(sk.eef_pos() + [-0.06, 0, 0.04], tol=0.015, budget=20)

    def guess(self):
        # a guess of how many are left, made once: a guessed total count minus the one already moved
        if self.guessed:
            return self.memory
        counts = self.env.COUNTS[self.env.variant]
        return int(self.rng.choice(counts)) - self.env.moved()


class MicrowaveBreadsticksExpert(_ObjectSetExpert):
    def plan(self):
        if self.env.starts_closed:
            yield from self.open_with_button()
        yield from super().plan()

    def open_with_button(self):
        """Drive in front of the panel, press the "open" button with closed fingers, back off, drive back and
        let the released door swing open."""
        env, sk = self.env, self.skills
        mw = env.container
        yield from sk.drive(env.PRESS_BASE_OFFSET)
        sk.gripper = GRIPPER_CLOSED
        front, push = mw.button_front(env.sim)
        yield from sk.move(front - 0.06 * push, tol=0.01)
        yield from sk.move(front + 0.02 * push, tol=0.005, budget=40, max_speed=0.3,
                           until=lambda: not mw.latched(env.sim))
        yield from sk.move(front - 0.10 * push, tol=0.02)
        yield from sk.move(HOME, tol=0.03)
        yield from sk.drive()
        for _ in range(80):  # it comes to rest square (~1.57 rad; its spring aims further, the panel's wall stops it)
            if mw.door_angle(env.sim, 0) > 1.45:
                break
            yield sk.hold()
        sk.gripper = GRIPPER_OPEN


class RelocateBowlsExpert(_ObjectSetExpert):
    pass
