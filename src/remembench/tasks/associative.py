"""Object-associative tasks: wash a fruit in the sink and bring it back to where it came from."""

from __future__ import annotations

import numpy as np

from remembench.kitchen.fixtures import Counter, Saucer, Sink
from remembench.kitchen.objects import FRUIT, kind
from remembench.tasks.base import EpisodeSpec, KitchenTaskEnv
from remembench.tasks.layout import COUNTER_X, COUNTER_Y, TOP_Z

SAUCER_COLORS = {"white": (0.95, 0.95, 0.93, 1), "blue": (0.35, 0.50, 0.80, 1), "green": (0.45, 0.70, 0.50, 1),
                 "cream": (0.93, 0.87, 0.70, 1)}
WASH_STEPS = 20  # 1 s under running water counts as washed
STILL_STEPS = 20  # decisions start once the washed fruit has been held still for 1 s
SINK_CENTER = (0.62, 0.0)


class WashTaskEnv(KitchenTaskEnv):
    """A counter with a sink in the middle, water running; one fruit to be washed."""

    CATEGORY = "object-associative"

    def build_scene(self):
        self.sink = Sink("sink", SINK_CENTER, top_z=TOP_Z)
        self.add_fixture(Counter("counter", COUNTER_X, COUNTER_Y, TOP_Z, hole=self.sink.hole, hole_depth=self.sink.depth))
        self.add_fixture(self.sink)
        for f in FRUIT:
            self.add_object(f"fruit_{f}", kind(FRUIT, f), density=500)
        self.build_extra()

    def build_extra(self):
        pass

    @property
    def fruit(self) -> str:
        return f"fruit_{self.spec.params['fruit']}"

    def _start_wash_tracking(self):
        self.sink.lever.set_angle(self.sim, 0.7)  # water already running in these tasks
        self.washed_steps = 0
        self.still_steps = 0
        self.put_down = None  # where the washed fruit was first set down (task-specific): the memory-dependent choice

    def task_step(self):
        p = self.object_pos(self.fruit)
        if self.sink.water_on(self.sim) and self.sink.contains(p):
            self.washed_steps += 1
        v = self.sim.data.get_joint_qvel(self.objects[self.fruit].joints[0])[:3]
        held_still = self.washed and self.gripper_holding(self.fruit) and p[2] > TOP_Z + 0.08 and np.linalg.norm(v) < 0.02
        self.still_steps = self.still_steps + 1 if held_still else 0
        if self.put_down is None and self.washed and self.fruit_resting() and not self.sink.contains(p):
            self.put_down = self.put_down_place()

    def put_down_place(self):
        """Where the washed fruit came to rest outside the sink (the task's choice; see milestones)."""
        raise NotImplementedError

    def milestones(self):
        return {"fruit_picked": self.gripper_holding(self.fruit), "washed": self.washed,
                "out_of_sink": self.washed and self.out_of_sink()}

    def lifted_out(self) -> bool:
        """Washed fruit held still above the counter for 1 s: the arm has come to rest (its posture
        no longer shows where it reached before)."""
        return self.still_steps >= STILL_STEPS

    def out_of_sink(self) -> bool:
        """Washed fruit carried up and out of the basin (held, above the counter top)."""
        p = self.object_pos(self.fruit)
        return self.gripper_holding(self.fruit) and p[2] > TOP_Z + 0.05 and not self.sink.contains(p)

    @property
    def washed(self) -> bool:
        return self.washed_steps >= WASH_STEPS

    def fruit_resting(self) -> bool:
        v = self.sim.data.get_joint_qvel(self.objects[self.fruit].joints[0])
        return np.linalg.norm(v[:3]) < 0.05 and not self.gripper_holding(self.fruit)


class WashAndReturnToContainer(WashTaskEnv):
    """Two identical saucers beside the sink; the fruit starts on one of them and must go back to that one."""

    TASK = "WashAndReturnToContainer"
    MEMORY_VARIABLE = "which_saucer"
    MEMORY_ERRORS = (("put_on_wrong_saucer",),)
    HORIZONS = {"lite": 400, "full": 1200}
    DESCRIPTION = "Take the fruit from its saucer, wash it in the sink, put it back on the same saucer."
    SAUCER_XY = {"lite": ((0.56, 0.27), (0.56, -0.27)), "full": ((0.56, 0.27), (0.56, -0.27))}

    def build_extra(self):
        self.saucers = [self.add_fixture(Saucer(f"saucer{i}", (*xy, TOP_Z), radius=0.07))
                        for i, xy in enumerate(self.SAUCER_XY[self.variant])]

    @property
    def num_choices(self):
        return len(self.saucers)

    def sample_episode(self, rng):
        fruit = str(rng.choice(list(FRUIT)))
        color = str(rng.choice(list(SAUCER_COLORS)))
        side = int(rng.integers(2)) if self.forced_memory is None else int(self.forced_memory)
        jitter = rng.uniform(-0.015, 0.015, size=(2, 2))
        names = ["left", "right"]
        instruction = (f"Pick up the {fruit} from its saucer, wash it in the sink, "
                       f"then put it back on the saucer it came from.")
        return EpisodeSpec(instruction, dict(fruit=fruit, saucer_color=color, saucer=side,
                                             saucer_xy=(np.array(self.SAUCER_XY[self.variant]) + jitter).tolist(),
                                             fruit_yaw=float(rng.uniform(-0.4, 0.4))),
                           memory_value=names[side], memory_class=side)

    def apply_episode(self, spec):
        self._start_wash_tracking()
        for i, s in enumerate(self.saucers):
            xy = spec.params["saucer_xy"][i]
            s.pos = (xy[0], xy[1], TOP_Z)
            self.set_body_pos(s.name, s.pos)
            gids = [self.sim.model.geom_name2id(f"{s.name}_base")] + [self.sim.model.geom_name2id(f"{s.name}_rim{k}")
                                                                     for k in range(12)]
            self.sim.model.geom_rgba[gids] = SAUCER_COLORS[spec.params["saucer_color"]]
        i = spec.params["saucer"]
        self.place_object(self.fruit, spec.params["saucer_xy"][i], TOP_Z + 0.006, yaw=spec.params["fruit_yaw"])

    def on_saucer(self) -> int | None:
        p = self.object_pos(self.fruit)
        for i, s in enumerate(self.saucers):
            if s.contains(p):
                return i
        return None

    def is_success(self):
        return self.washed and self.on_saucer() == self.spec.params["saucer"] and self.fruit_resting()

    def put_down_place(self):
        i = self.on_saucer()
        return -1 if i is None else i  # -1: on the counter or floor, on neither saucer

    def milestones(self):
        right = self.spec.params["saucer"]
        return {**super().milestones(), "put_on_right_saucer": self.put_down == right,
                "put_on_wrong_saucer": self.put_down is not None and self.put_down not in (right, -1),
                "put_down_elsewhere": self.put_down == -1}

    def cue_window(self):
        return not self.washed and self.on_saucer() is not None

    def decision_step(self):
        # washed and lifted out of the sink, not yet back: the two empty saucers look the same
        return self.washed and self.on_saucer() is None and self.lifted_out()

    def memory_needed(self):
        return self.washed and self.on_saucer() is None and self.out_of_sink()


class WashAndReturnToOriginalSpot(WashTaskEnv):
    """The fruit starts on the bare counter at one of a few spots and must return to that spot (4 cm)."""

    TASK = "WashAndReturnToOriginalSpot"
    MEMORY_VARIABLE = "original_position"
    MEMORY_ERRORS = (("put_down_wrong_spot",),)
    HORIZONS = {"lite": 400, "full": 1200}
    DESCRIPTION = "Wash the fruit in the sink and put it back exactly where it was."
    SPOTS = {"lite": ((0.50, 0.25), (0.68, 0.25), (0.50, -0.25), (0.68, -0.25)),
             "full": ((0.48, 0.22), (0.60, 0.30), (0.72, 0.22), (0.48, -0.22), (0.60, -0.30), (0.72, -0.22))}
    RADIUS = 0.04

    @property
    def num_choices(self):
        return len(self.SPOTS[self.variant])

    def sample_episode(self, rng):
        fruit = str(rng.choice(list(FRUIT)))
        spot = int(rng.integers(self.num_choices)) if self.forced_memory is None else int(self.forced_memory)
        xy = np.array(self.SPOTS[self.variant][spot]) + rng.uniform(-0.01, 0.01, 2)
        instruction = f"Wash the {fruit} in the sink, then put it back exactly where it was on the counter."
        return EpisodeSpec(instruction, dict(fruit=fruit, spot=spot, start_xy=xy.tolist(),
                                             fruit_yaw=float(rng.uniform(-0.4, 0.4))),
                           memory_value=xy.tolist(), memory_class=spot)

    def apply_episode(self, spec):
        self._start_wash_tracking()
        self.place_object(self.fruit, spec.params["start_xy"], TOP_Z, yaw=spec.params["fruit_yaw"])

    def on_counter(self) -> bool:
        p = self.object_pos(self.fruit)
        return abs(p[2] - TOP_Z - self.object_kinds[self.fruit].half_height) < 0.02

    def near_start(self) -> bool:
        p = self.object_pos(self.fruit)
        return bool(np.hypot(*(p[:2] - np.array(self.spec.params["start_xy"]))) < self.RADIUS)

    def is_success(self):
        return self.washed and self.near_start() and self.on_counter() and self.fruit_resting()

    def put_down_place(self):
        return "right" if self.near_start() and self.on_counter() else "wrong"

    def milestones(self):
        return {**super().milestones(), "put_down_right_spot": self.put_down == "right",
                "put_down_wrong_spot": self.put_down == "wrong"}

    def cue_window(self):
        return not self.washed and self.on_counter()

    def decision_step(self):
        return self.washed and self.lifted_out()

    def memory_needed(self):
        return self.washed and self.out_of_sink()
