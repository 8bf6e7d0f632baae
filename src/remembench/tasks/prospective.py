"""Prospective-memory tasks: the robot must keep track of elapsed time since an event it caused."""

from __future__ import annotations

import numpy as np

from remembench.kitchen.fixtures import Counter, Saucer, Stove
from remembench.kitchen.objects import MEAT, VEGETABLES, kind
from remembench.tasks.base import CONTROL_FREQ, EpisodeSpec, KitchenTaskEnv
from remembench.tasks.layout import COUNTER_X, COUNTER_Y, TOP_Z

DECISION_AFTER_S = 3.0  # the arm has settled beside the knob by then; the earliest window starts at 3.25 s
PAN_COLORS = {"steel pan": (0.55, 0.57, 0.60, 1), "black pan": (0.10, 0.10, 0.11, 1), "copper pan": (0.72, 0.45, 0.25, 1)}


class CookingTaskEnv(KitchenTaskEnv):
    """Stove with two burners; a pan with food on one of them. Tracks each burner's on-periods."""

    CATEGORY = "prospective"
    MEMORY_VARIABLE = "elapsed_time_since_on"
    MEMORY_ERRORS = (("off_early", "off_late"),)
    # durations (s) per variant and the tolerance on each side of the target
    DURATIONS = {"lite": (4.0, 5.5, 7.0), "full": (8.0, 14.0, 20.0)}
    TOLERANCE = {"lite": 0.75, "full": 3.0}

    def build_scene(self):
        self.add_fixture(Counter("counter", COUNTER_X, COUNTER_Y, TOP_Z))
        self.stove = self.add_fixture(Stove("stove", (0.66, 0.0), burner_offsets=((0.0, 0.13), (0.0, -0.13)), top_z=TOP_Z))
        self.pan_radius = 0.085
        self._build_pan()
        for m in MEAT:
            self.add_object(f"meat_{m.replace(' ', '_')}", kind(MEAT, m), density=900)

    def _build_pan(self):
        # the pan is a fixture body moved onto the chosen burner at reset (not grasped in these tasks)
        self.pan = self.add_fixture(Saucer("pan", (0.66, 0.13, TOP_Z + 0.019), radius=self.pan_radius,
                                           rgba=PAN_COLORS["steel pan"]))

    @property
    def durations(self):
        return self.DURATIONS[self.variant]

    @property
    def tol_steps(self) -> int:
        return int(round(self.TOLERANCE[self.variant] * CONTROL_FREQ))

    @property
    def num_choices(self) -> int:
        return len(self.durations)

    def _reset_burners(self):
        for k in self.stove.knobs:
            k.set_angle(self.sim, 0.0)
        self.on_since = [None] * len(self.stove.knobs)  # step when each burner was turned on
        self.periods = [[] for _ in self.stove.knobs]  # finished (start, end) on-periods per burner

    def _place_pan(self, burner: int, pan_name: str, meat: str):
        p = self.stove.burner_pos(burner)
        self.set_body_pos("pan", [p[0], p[1], TOP_Z + 0.019])
        self.pan.pos = (p[0], p[1], TOP_Z + 0.019)
        gid = [self.sim.model.geom_name2id("pan_base")] + [self.sim.model.geom_name2id(f"pan_rim{k}") for k in range(12)]
        self.sim.model.geom_rgba[gid] = PAN_COLORS[pan_name]
        self.place_object(f"meat_{meat}", p[:2], TOP_Z + 0.025)

    def _track_burners(self):
        for i in range(len(self.stove.knobs)):
            on = self.stove.burner_on(self.sim, i)
            if on and self.on_since[i] is None:
                self.on_since[i] = self.t
            elif not on and self.on_since[i] is not None:
                self.periods[i].append((self.on_since[i], self.t))
                self.on_since[i] = None

    def _timing(self, elapsed_steps: int, target_s: float) -> str:
        """"early", "on_time" or "late": an interval against its target +- the tolerance."""
        err = elapsed_steps - target_s * CONTROL_FREQ
        return "on_time" if abs(err) <= self.tol_steps else ("early" if err < 0 else "late")

    def _burner_milestones(self) -> dict[str, bool]:
        b = self.spec.params["burner"]
        return {"burner_on": self.on_since[b] is not None or bool(self.periods[b]),
                "wrong_burner_on": any(self.on_since[j] is not None or self.periods[j]
                                       for j in range(len(self.stove.knobs)) if j != b)}

    def elapsed_steps(self, burner: int) -> int | None:
        s = self.on_since[burner]
        return None if s is None else self.t - s

    def duration_class(self, elapsed_steps: int) -> int:
        """Which duration's window the elapsed time is nearest to."""
        return int(np.argmin([abs(elapsed_steps / CONTROL_FREQ - d) for d in self.durations]))

    def _cooked_right(self, burner: int, target_s: float, start_after: int = -1) -> bool:
        """The first on-period of ``burner`` (starting after step ``start_after``) lasted target +- tolerance."""
        periods = [p for p in self.periods[burner] if p[0] > start_after]
        if not periods:
            return False
        s, e = periods[0]
        return self._timing(e - s, target_s) == "on_time"


class CookMeat(CookingTaskEnv):
    """Turn the burner under the pan on, wait the stated time, turn it off."""

    TASK = "CookMeat"
    HORIZONS = {"lite": 260, "full": 900}
    DESCRIPTION = "Turn on the burner under the pan, cook for the stated time, turn it off."

    def sample_episode(self, rng):
        burner = int(rng.integers(2))
        pan = str(rng.choice(list(PAN_COLORS)))
        meat = str(rng.choice(list(MEAT)))
        ci = int(rng.integers(self.num_choices)) if self.forced_memory is None else int(self.forced_memory)
        d = self.durations[ci]
        side = "left" if burner == 0 else "right"
        instruction = (f"Turn on the {side} burner under the {pan} with the {meat}, cook it for {d:g} seconds, "
                       f"then turn the burner off.")
        return EpisodeSpec(instruction, dict(burner=burner, pan=pan, meat=meat, duration_s=d, duration_index=ci),
                           memory_value=None, memory_class=ci)

    def apply_episode(self, spec):
        self._reset_burners()
        self._place_pan(spec.params["burner"], spec.params["pan"], spec.params["meat"])

    def task_step(self):
        self._track_burners()

    def is_success(self):
        b = self.spec.params["burner"]
        other_never_on = all(not self.periods[j] and self.on_since[j] is None for j in range(2) if j != b)
        return self._cooked_right(b, self.spec.params["duration_s"]) and self.on_since[b] is None and other_never_on

    def milestones(self):
        b = self.spec.params["burner"]
        off = self._timing(self.periods[b][0][1] - self.periods[b][0][0], self.spec.params["duration_s"]) \
            if self.periods[b] else None
        return {**self._burner_milestones(), "burner_off": off is not None,
                **{f"off_{k}": off == k for k in ("early", "on_time", "late")}}

    def memory_now(self):
        e = self.elapsed_steps(self.spec.params["burner"])
        return None if e is None else e / CONTROL_FREQ

    def cue_window(self):
        # the switch-on moment is the cue: visible only on the step the flame appears
        e = self.elapsed_steps(self.spec.params["burner"])
        return e is not None and e <= 1

    def decision_step(self):
        # burner on, arm parked beside the knob: nothing in view tells how long it has been on
        e = self.elapsed_steps(self.spec.params["burner"])
        return e is not None and e >= DECISION_AFTER_S * CONTROL_FREQ and not self.periods[self.spec.params["burner"]]

    def memory_class_now(self):
        e = self.elapsed_steps(self.spec.params["burner"])
        return None if e is None else self.duration_class(e)


class CookMeatAndVegetable(CookingTaskEnv):
    """Burner on; after d1 put the vegetable into the pan; d2 after that, burner off."""

    TASK = "CookMeatAndVegetable"
    MEMORY_VARIABLE = "elapsed_times"
    # the vegetable goes in early, on time or late, or the burner goes off first; then the burner's timing
    MEMORY_ERRORS = (("add_early", "add_late", "off_before_adding"), ("off_early", "off_late"))
    HORIZONS = {"lite": 500, "full": 1400}
    DESCRIPTION = "Turn the burner on, add the vegetable after d1 seconds, turn the burner off d2 seconds later."
    # Lite's first delay leaves time to pick the vegetable (held over the pan by ~6.1 s), settle, and lower it
    # (~0.85 s). Each timer's two delays lie far enough apart that the longer one is still being waited for well
    # past their midpoint (where the decision steps' memory class changes), else the probe never sees its class.
    # Lite's windows (+-0.75 s) then leave gaps: the memoryless expert draws a delay, then a time in its window.
    ADD_DELAYS = {"lite": (8.0, 11.0), "full": (10.0, 16.0)}
    OFF_DELAYS = {"lite": (4.0, 6.5), "full": (8.0, 14.0)}
    # the vegetable waits beside the pan's burner, on the counter toward the robot or further out
    VEG_SPOTS = {"lite": ((0.47, 0.30), (0.60, 0.33)), "full": ((0.47, 0.34), (0.62, 0.38))}
    # vegetable picked and held still over the pan by then: the hold starts by ~6.1 s in lite (seeds 100-115) and
    # ~6.4 s in full (seeds 0-5), and the arm's posture keeps settling for a while after it, a transient that
    # would date the first decision frames
    ADD_DECISION_AFTER_S = {"lite": 7.0, "full": 8.0}
    OFF_DECISION_AFTER_S = 3.0  # arm back beside the knob by then

    def build_scene(self):
        super().build_scene()
        for v in VEGETABLES:
            self.add_object(f"veg_{v}", kind(VEGETABLES, v), density=600)

    @property
    def num_choices(self):
        return len(self.ADD_DELAYS[self.variant]) * len(self.OFF_DELAYS[self.variant])

    @property
    def veg(self) -> str:
        return f"veg_{self.spec.params['vegetable']}"

    def sample_episode(self, rng):
        burner = int(rng.integers(2))
        pan = str(rng.choice(list(PAN_COLORS)))
        meat = str(rng.choice(list(MEAT)))
        veg = str(rng.choice(list(VEGETABLES)))
        n_off = len(self.OFF_DELAYS[self.variant])
        ci = int(rng.integers(self.num_choices)) if self.forced_memory is None else int(self.forced_memory)
        d1 = self.ADD_DELAYS[self.variant][ci // n_off]
        d2 = self.OFF_DELAYS[self.variant][ci % n_off]
        spot = int(rng.integers(2))
        xy = np.array(self.VEG_SPOTS[self.variant][spot]) * [1, 1 if burner == 0 else -1] + rng.uniform(-0.01, 0.01, 2)
        side = "left" if burner == 0 else "right"
        instruction = (f"Turn on the {side} burner under the {pan} with the {meat}, add the {veg} to the pan after "
                       f"{d1:g} seconds, then turn the burner off {d2:g} seconds after adding it.")
        return EpisodeSpec(instruction, dict(burner=burner, pan=pan, meat=meat, vegetable=veg, add_delay_s=d1,
                                             off_delay_s=d2, veg_xy=xy.tolist(), veg_spot=spot),
                           memory_value=None, memory_class=ci)

    def apply_episode(self, spec):
        self._reset_burners()
        self._place_pan(spec.params["burner"], spec.params["pan"], spec.params["meat"])
        self.place_object(self.veg, spec.params["veg_xy"], TOP_Z)  # long side along x: fingers close across it
        self.added_at = None  # step when the vegetable came to rest in the pan

    def veg_in_pan(self) -> bool:
        p = self.object_pos(self.veg)
        return self.pan.contains(p) and not self.gripper_holding(self.veg)

    def task_step(self):
        self._track_burners()
        if self.added_at is None and self.veg_in_pan():
            self.added_at = self.t

    def is_success(self):
        b = self.spec.params["burner"]
        if self.added_at is None or self.on_since[b] is not None or not self.periods[b]:
            return False
        start, end = self.periods[b][0]
        ok_add = self._timing(self.added_at - start, self.spec.params["add_delay_s"]) == "on_time"
        ok_off = self._timing(end - self.added_at, self.spec.params["off_delay_s"]) == "on_time"
        other_never_on = all(not self.periods[j] and self.on_since[j] is None for j in range(2) if j != b)
        return ok_add and ok_off and other_never_on

    def milestones(self):
        b = self.spec.params["burner"]
        starts = [p[0] for p in self.periods[b]] + ([self.on_since[b]] if self.on_since[b] is not None else [])
        add = off = None
        if self.added_at is not None and starts:
            add = self._timing(self.added_at - starts[0], self.spec.params["add_delay_s"])
        ends = [e for _, e in self.periods[b] if self.added_at is not None and e > self.added_at]
        if ends:
            off = self._timing(ends[0] - self.added_at, self.spec.params["off_delay_s"])
        return {**self._burner_milestones(), "veg_grasped": self.gripper_holding(self.veg),
                "veg_added": self.added_at is not None,
                **{f"add_{k}": add == k for k in ("early", "on_time", "late")},
                "off_before_adding": bool(self.periods[b]) and (self.added_at is None
                                                                or self.periods[b][0][1] <= self.added_at),
                "burner_off_after_adding": off is not None,
                **{f"off_{k}": off == k for k in ("early", "on_time", "late")}}

    def memory_now(self):
        b = self.spec.params["burner"]
        e = self.elapsed_steps(b)
        since_add = None if self.added_at is None else (self.t - self.added_at) / CONTROL_FREQ
        return {"since_on_s": None if e is None else e / CONTROL_FREQ, "since_added_s": since_add}

    def _phase(self):
        e = self.elapsed_steps(self.spec.params["burner"])
        if e is None:
            return None, None
        if self.added_at is None:
            return "add", e
        return "off", self.t - self.added_at

    def cue_window(self):
        phase, e = self._phase()
        return phase is not None and e <= 1

    def decision_step(self):
        phase, e = self._phase()
        if phase == "add":
            return e >= self.ADD_DECISION_AFTER_S[self.variant] * CONTROL_FREQ
        if phase == "off":
            return e >= self.OFF_DECISION_AFTER_S * CONTROL_FREQ
        return False

    def memory_class_now(self):
        phase, e = self._phase()
        if phase is None:
            return None
        delays = self.ADD_DELAYS[self.variant] if phase == "add" else self.OFF_DELAYS[self.variant]
        # (decision context, class): which timer is running, and which of its delays it is nearest to
        return (0 if phase == "add" else 1), int(np.argmin([abs(e / CONTROL_FREQ - d) for d in delays]))

    def chance_level(self):
        return 1.0 / self.num_choices
