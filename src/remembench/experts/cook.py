"""Experts for the prospective tasks: switch a burner on, keep time, switch it off (and add food on time)."""

from __future__ import annotations

import numpy as np

from remembench.experts.base import Expert
from remembench.experts.skills import GRIPPER_CLOSED
from remembench.tasks.base import CONTROL_FREQ
from remembench.tasks.layout import TOP_Z

# How many steps before the stated time the expert starts acting, measured from its own episodes (lite and full,
# 2026-12-12): the off-push takes 11 steps from the waiting pose until the flame goes out, lowering the vegetable
# and letting go 16-18 steps until it rests in the pan. Leads that are too short put every event late in its
# window (0.25 s and 0.65 s of the 0.75 s lite tolerance), which also pushes the memoryless expert's uniformly
# drawn events out of the last window: its success fell below chance (0.16 against 0.25).
PUSH_LEAD_STEPS = 11
ADD_LEAD_STEPS = 17


class CookMeatExpert(Expert):
    """Memory: the step at which it saw the flame come on."""

    def plan(self):
        env, sk = self.env, self.skills
        b = env.spec.params["burner"]
        knob = env.stove.knobs[b]
        target = env.spec.params["duration_s"] * CONTROL_FREQ
        yield from sk.push_lever(knob.tip_pos(env.sim), direction=-1.0, lift=False,
                                 until=lambda: knob.angle(env.sim) > knob.max_angle - 0.03)
        # the flame is the cue: remember when it came on
        on_at = env.on_since[b] if env.on_since[b] is not None else env.t
        self.remember(on_at)
        yield from self._wait_and_switch_off(knob, target)

    def _wait_and_switch_off(self, knob, target_steps, since=None):
        """Wait beside the tipped knob until ``target_steps`` after the remembered event, then push it back."""
        env, sk = self.env, self.skills
        tip = knob.tip_pos(env.sim)
        pivot = env.sim.data.get_body_xpos(f"{knob.name}_lever")
        # wait on the far side of the tipped lever, below its tipped top (0.045 m above the pivot), so
        # the push back is nearly perpendicular to it; come down clear of the top
        h = 0.045
        ready = np.array([pivot[0], tip[1] - 0.035, pivot[2] + h])
        sk.gripper = GRIPPER_CLOSED  # open fingers are 8 cm wide: they would land on the lever
        yield from sk.move(sk.eef_pos() + [0, 0, 0.04], tol=0.015)
        yield from sk.move([ready[0], ready[1], tip[2] + 0.03], tol=0.015)
        yield from sk.move(ready, tol=0.006, max_speed=0.3)
        while True:
            on_at = self.recall(commit=False) if env.decision_step() else self.memory
            if since is not None:
                on_at = on_at[since]
            if env.t - on_at >= target_steps - PUSH_LEAD_STEPS:
                self.commit()
                break
            yield sk.hold(ready)
        push_to = np.array([tip[0], pivot[1] + 0.03, ready[2]])
        yield from sk.move(push_to, tol=0.01, budget=30, max_speed=0.5, until=lambda: knob.angle(env.sim) < 0.15)
        yield from sk.move(push_to + [0, 0, 0.07], tol=0.02)

    def guess(self):
        """Guess when the flame came on. Made once, at the first decision step: the guess is placed so that the
        switch-off falls at a time drawn uniformly over every duration's window, whatever the stated duration (the
        true elapsed time only anchors that draw: a first decision reached late must not shift it)."""
        if self.guessed:
            return self.memory
        env = self.env
        lo = min(env.durations) * CONTROL_FREQ - env.tol_steps
        hi = max(env.durations) * CONTROL_FREQ + env.tol_steps
        target = env.spec.params["duration_s"] * CONTROL_FREQ
        guessed_elapsed = env.elapsed_steps(env.spec.params["burner"]) + target - self.rng.uniform(lo, hi)
        return env.t - guessed_elapsed


class CookMeatAndVegetableExpert(CookMeatExpert):
    """Memory: the steps at which the flame came on and at which the vegetable went into the pan."""

    def plan(self):
        env, sk = self.env, self.skills
        b = env.spec.params["burner"]
        knob = env.stove.knobs[b]
        yield from sk.push_lever(knob.tip_pos(env.sim), direction=-1.0, lift=False,
                                 until=lambda: knob.angle(env.sim) > knob.max_angle - 0.03)
        self.remember({"on": env.on_since[b] if env.on_since[b] is not None else env.t, "added": None})
        # fetch the vegetable while the first timer runs and hold it still over the pan
        veg = self.obj_pos(env.veg)
        carry = TOP_Z + 0.16
        # travel high: a low hand would knock the other burner's lever on the way
        yield from sk.move(sk.eef_pos() + [0, 0, 0.06], tol=0.02)
        yield from sk.move([veg[0], veg[1], carry], tol=0.02)
        yield from sk.pick(veg, carry)
        pan = env.stove.burner_pos(b)
        over = np.array([pan[0], pan[1], carry])
        yield from sk.move(over, tol=0.008)
        add_at = env.spec.params["add_delay_s"] * CONTROL_FREQ
        while True:
            mem = self.recall(commit=False) if env.decision_step() else self.memory
            if env.t - mem["on"] >= add_at - ADD_LEAD_STEPS:
                self.commit()
                break
            yield sk.hold(over)
        yield from sk.move(pan + [0, 0, 0.05], tol=0.01, max_speed=0.6)
        yield from sk.set_gripper(-1.0, steps=6)
        for _ in range(10):
            if env.added_at is not None:
                break
            yield sk.hold()
        self.memory = dict(self.memory, added=env.added_at if env.added_at is not None else env.t)
        self.guessed = False
        self.committed = False  # the vegetable is in: the second timer is a fresh decision
        yield from sk.move(sk.eef_pos() + [0, 0, 0.06], tol=0.02)
        yield from self._wait_and_switch_off(knob, env.spec.params["off_delay_s"] * CONTROL_FREQ, since="added")

    def guess(self):
        """One guess per timer, made at its first decision step (see CookMeatExpert.guess)."""
        if self.guessed:
            return self.memory
        env = self.env
        phase, elapsed = env._phase()
        if phase == "add":
            delays, key = env.ADD_DELAYS[env.variant], "on"
            target = env.spec.params["add_delay_s"] * CONTROL_FREQ
        else:
            delays, key = env.OFF_DELAYS[env.variant], "added"
            target = env.spec.params["off_delay_s"] * CONTROL_FREQ
        # a delay drawn at random, then a time within its window (lite's windows do not tile the range)
        drawn = float(self.rng.choice(delays)) * CONTROL_FREQ
        guessed_elapsed = elapsed + target - self.rng.uniform(drawn - env.tol_steps, drawn + env.tol_steps)
        return dict(self.memory, **{key: env.t - guessed_elapsed})
