"""Spatial-memory tasks: an item is seen in one of several drawers, the drawers are closed, and the
robot must go back to the right one."""

from __future__ import annotations

from remembench.kitchen.fixtures import Counter, DrawerUnit, Sink
from remembench.kitchen.objects import BOTTLES, FRUIT, kind
from remembench.tasks.base import CONTROL_FREQ, EpisodeSpec, KitchenTaskEnv
from remembench.tasks.layout import COUNTER_X, COUNTER_Y, TOP_Z

CLOSED = 0.015  # a drawer pulled out less than this counts as closed
SETTLE_STEPS = 30  # decision steps start 1.5 s after the last drawer closed: the arm is parked by then


class DrawerTaskEnv(KitchenTaskEnv):
    """A drawer unit on the counter, all drawers open at the start; a small sink to the right."""

    CATEGORY = "spatial"
    NUM_DRAWERS = {"lite": 3, "full": 3}
    OPEN = 0.15
    # full: after closing the drawers the robot must wait this long before reopening one (a longer
    # gap between cue and decision); reopening early fails the episode
    HOLD_S = {"lite": 0.0, "full": 20.0}

    def build_scene(self):
        n = self.NUM_DRAWERS[self.variant]
        self.drawers = self.add_fixture(DrawerUnit("drawers", (0.80, 0.13), num_drawers=n,
                                                   top_z=TOP_Z, travel=self.OPEN + 0.01))
        self.sink = Sink("sink", (0.56, -0.30), half=(0.09, 0.10), top_z=TOP_Z, depth=0.12)
        self.add_fixture(Counter("counter", COUNTER_X, COUNTER_Y, TOP_Z, hole=self.sink.hole, hole_depth=self.sink.depth))
        self.add_fixture(self.sink)
        self.build_items()

    @property
    def num_choices(self):
        return self.NUM_DRAWERS[self.variant]

    def open_all(self):
        self.closed_at, self.reopened_early = None, False
        self.reopened = None  # the first drawer opened after all were closed: the memory-dependent choice
        for i in range(self.drawers.num_drawers):
            self.drawers.set_opening(self.sim, i, self.OPEN)
        self.sink.lever.set_angle(self.sim, 0.0)
        self.sim.forward()

    def put_in_drawer(self, name: str, i: int, dx: float = 0.0):
        c = self.drawers.inside_pos(self.sim, i)
        self.place_object(name, (c[0] + dx, c[1]), c[2] - 0.005)

    @property
    def hold_steps(self) -> int:
        return int(round(self.HOLD_S[self.variant] * CONTROL_FREQ))

    def hold_phrase(self) -> str:
        return f", wait {self.HOLD_S[self.variant]:g} seconds," if self.hold_steps else ","

    def track_hold(self) -> None:
        """Remember when all drawers were first closed; flag a drawer reopened before the wait is over."""
        if self.closed_at is None:
            if self.all_closed():
                self.closed_at = self.t
            return
        if self.t - self.closed_at < self.hold_steps and not self.all_closed():
            self.reopened_early = True
        if self.reopened is None:
            self.reopened = next((i for i in range(self.drawers.num_drawers) if self.drawers.is_open(self.sim, i)), None)

    def hold_respected(self) -> bool:
        return self.closed_at is not None and not self.reopened_early

    def task_step(self):
        self.track_hold()

    def milestones(self):
        closed = self.closed_at is not None
        held = closed and self.gripper_holding(self.item)
        return {"drawers_closed": closed,
                "reopened_right": self.reopened == self.spec.params["drawer"],
                "reopened_wrong": self.reopened is not None and self.reopened != self.spec.params["drawer"],
                "item_grasped": held,
                "item_out_of_drawer": held and self.item_drawer(self.item) is None}

    def settled_closed(self) -> bool:
        return self.closed_at is not None and self.t - self.closed_at >= SETTLE_STEPS and self.all_closed()

    def all_closed(self) -> bool:
        return all(self.drawers.opening(self.sim, i) < CLOSED for i in range(self.drawers.num_drawers))

    def item_drawer(self, name: str) -> int | None:
        p = self.object_pos(name)
        for i in range(self.drawers.num_drawers):
            if self.drawers.contains(self.sim, i, p):
                return i
        return None


class RetrieveFruit(DrawerTaskEnv):
    """The fruit is seen in one open drawer; close all drawers, then fetch it and put it in the sink."""

    TASK = "RetrieveFruit"
    MEMORY_VARIABLE = "fruit_drawer"
    MEMORY_ERRORS = (("reopened_wrong",),)
    HORIZONS = {"lite": 420, "full": 1000}
    DESCRIPTION = "See which drawer holds the fruit, close all drawers, then fetch the fruit into the sink."

    def build_items(self):
        for f in FRUIT:
            self.add_object(f"fruit_{f}", kind(FRUIT, f), density=500)

    @property
    def item(self) -> str:
        return f"fruit_{self.spec.params['fruit']}"

    def sample_episode(self, rng):
        fruit = str(rng.choice(list(FRUIT)))
        i = int(rng.integers(self.num_choices)) if self.forced_memory is None else int(self.forced_memory)
        n = self.num_choices
        instruction = (f"Close the {n} drawers{self.hold_phrase()} then take the {fruit} back out of its drawer "
                       f"and put it in the sink.")
        return EpisodeSpec(instruction, dict(fruit=fruit, drawer=i, dx=float(rng.uniform(-0.025, 0.01))),
                           memory_value=i, memory_class=i)

    def apply_episode(self, spec):
        self.open_all()
        self.put_in_drawer(self.item, spec.params["drawer"], spec.params["dx"])

    def is_success(self):
        return (self.sink.contains(self.object_pos(self.item)) and not self.gripper_holding(self.item)
                and self.hold_respected())

    def cue_window(self):
        return self.drawers.is_open(self.sim, self.spec.params["drawer"]) and self.item_drawer(self.item) is not None

    def decision_step(self):
        # every drawer shut and the fruit still inside: nothing in view says which drawer
        return self.settled_closed() and self.item_drawer(self.item) is not None


class RetrieveOil(DrawerTaskEnv):
    """Three bottles, one per drawer, seen while open; close all, then take out the named one."""

    TASK = "RetrieveOil"
    MEMORY_VARIABLE = "bottle_drawer"
    MEMORY_ERRORS = (("reopened_wrong",),)
    HORIZONS = {"lite": 400, "full": 1000}
    DESCRIPTION = "Note where each bottle is stored, close the drawers, then take out the named bottle."
    LIFT = 0.10  # the bottle counts as picked up when held this high above the counter, outside the drawers

    def build_items(self):
        for b in BOTTLES:
            self.add_object(f"bottle_{b.replace(' ', '_')}", kind(BOTTLES, b), density=700)

    @property
    def item(self) -> str:
        return f"bottle_{self.spec.params['bottle'].replace(' ', '_')}"

    def sample_episode(self, rng):
        bottles = list(BOTTLES)
        target = str(rng.choice(bottles))
        i = int(rng.integers(self.num_choices)) if self.forced_memory is None else int(self.forced_memory)
        others = [b for b in bottles if b != target]
        rng.shuffle(others)
        order = others[:]  # drawers other than i get the remaining bottles (or stay empty)
        layout = {}
        for d in range(self.num_choices):
            layout[d] = target if d == i else (order.pop() if order else None)
        instruction = f"Close the drawers{self.hold_phrase()} then open the one with the {target} and take the {target} out."
        return EpisodeSpec(instruction, dict(bottle=target, drawer=i, layout=layout,
                                             dx=rng.uniform(-0.02, 0.02, self.num_choices).tolist()),
                           memory_value=i, memory_class=i)

    def apply_episode(self, spec):
        self.open_all()
        for d, b in spec.params["layout"].items():
            if b is not None:
                self.put_in_drawer(f"bottle_{b.replace(' ', '_')}", int(d), spec.params["dx"][int(d)])

    def is_success(self):
        p = self.object_pos(self.item)
        return (self.gripper_holding(self.item) and p[2] > TOP_Z + self.LIFT and self.item_drawer(self.item) is None
                and self.hold_respected())

    def cue_window(self):
        return self.drawers.is_open(self.sim, self.spec.params["drawer"]) and self.item_drawer(self.item) is not None

    def decision_step(self):
        return self.settled_closed() and self.item_drawer(self.item) is not None
