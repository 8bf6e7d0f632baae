"""Object-set tasks: move every item of a set from a source to a container, then close it.

The source and the container sit at the two ends of the counter (y = +0.47 / -0.46), outside the
agent view's field (38 degrees) and out of the eye-in-hand view whenever the arm is back at its home
pose between trips. The count is seen only in the cue window (hovering over the source), so at
home the robot must remember how many items remain.
"""

from __future__ import annotations

import numpy as np

from remembench.kitchen.fixtures import Counter, DrawerUnit, Saucer
from remembench.kitchen.objects import BREAD, ObjectKind, kind
from remembench.tasks.base import EpisodeSpec, KitchenTaskEnv
from remembench.tasks.layout import COUNTER_X, COUNTER_Y, TOP_Z

HOME = np.array([0.50, 0.0, TOP_Z + 0.17])
SOURCE_XY = (0.45, 0.47)
PLATE_COLORS = {"white": (0.95, 0.95, 0.93, 1), "blue": (0.35, 0.50, 0.80, 1), "cream": (0.93, 0.87, 0.70, 1)}


class ObjectSetTaskEnv(KitchenTaskEnv):
    CATEGORY = "object-set"
    MEMORY_VARIABLE = "items_remaining"
    COUNTS = {"lite": (1, 2), "full": (1, 2, 3)}
    ITEM_PREFIX = "item"
    CONTAINER = "microwave"
    OPEN = 0.15

    def build_scene(self):
        self.add_fixture(Counter("counter", COUNTER_X, COUNTER_Y, TOP_Z))
        self.plate = self.add_fixture(Saucer("plate", (*SOURCE_XY, TOP_Z), radius=0.085))
        self.container = self.add_fixture(DrawerUnit(self.CONTAINER, (0.72, -0.46), num_drawers=1, drawer_width=0.17,
                                                     top_z=TOP_Z, travel=self.OPEN + 0.01))
        self.build_items()

    @property
    def num_choices(self):
        return len(self.COUNTS[self.variant])

    def items(self) -> list[str]:
        return [f"{self.ITEM_PREFIX}{i}" for i in range(self.spec.params["count"])]

    def in_container(self, name: str) -> bool:
        return self.container.contains(self.sim, 0, self.object_pos(name)) and not self.gripper_holding(name)

    def on_plate(self, name: str) -> bool:
        return self.plate.contains(self.object_pos(name))

    def moved(self) -> int:
        return sum(self.in_container(n) for n in self.items())

    def remaining(self) -> int:
        return sum(self.on_plate(n) for n in self.items())

    def task_step(self):
        # reaching down to an empty source is a wrong guess of the count: it fails the episode
        p = self.sim.data.get_site_xpos("gripper0_right_grip_site")
        near = np.hypot(p[0] - SOURCE_XY[0], p[1] - SOURCE_XY[1]) < self.plate.radius and p[2] < TOP_Z + 0.06
        if near and self.remaining() == 0:
            self.overreached = True

    def is_success(self):
        return (not self.overreached and all(self.container.contains(self.sim, 0, self.object_pos(n))
                                             for n in self.items())
                and self.container.opening(self.sim, 0) < 0.01)

    def at_home(self) -> bool:
        return np.linalg.norm(self.sim.data.get_site_xpos("gripper0_right_grip_site") - HOME) < 0.03

    def cue_window(self):
        p = self.sim.data.get_site_xpos("gripper0_right_grip_site")
        return bool(np.hypot(p[0] - SOURCE_XY[0], p[1] - SOURCE_XY[1]) < 0.06 and self.remaining() > 0
                    and self.moved() == 0)

    def decision_step(self):
        # back home after a trip, container still open: neither the plate nor the container is in view
        return self.moved() >= 1 and self.at_home() and self.container.opening(self.sim, 0) > 0.05

    def memory_now(self):
        return self.remaining()

    def memory_class_now(self):
        return min(self.remaining(), self.num_choices - 1)

    def _reset_set(self, rng_offsets):
        self.overreached = False
        self.container.set_opening(self.sim, 0, self.OPEN)
        n = self.spec.params["count"]
        for i, name in enumerate(self.items()):
            dy = (i - (n - 1) / 2) * 0.045 + rng_offsets[i]
            self.place_object(name, (SOURCE_XY[0], SOURCE_XY[1] + dy), TOP_Z + 0.006)
        gids = [self.sim.model.geom_name2id("plate_base")] + [self.sim.model.geom_name2id(f"plate_rim{k}")
                                                             for k in range(12)]
        self.sim.model.geom_rgba[gids] = PLATE_COLORS[self.spec.params["plate"]]


class MicrowaveBreadsticks(ObjectSetTaskEnv):
    """All breadsticks from the plate into the microwave (a microwave drawer), then close it."""

    TASK = "MicrowaveBreadsticks"
    HORIZONS = {"lite": 600, "full": 900}
    DESCRIPTION = "Move every breadstick from the plate into the microwave drawer, then close it."
    ITEM_PREFIX = "breadstick"

    def build_items(self):
        for i in range(max(self.COUNTS[self.variant])):
            self.add_object(f"breadstick{i}", kind(BREAD, "breadstick"), density=400)

    def sample_episode(self, rng):
        counts = self.COUNTS[self.variant]
        ci = int(rng.integers(len(counts))) if self.forced_memory is None else int(self.forced_memory)
        bread = str(rng.choice(list(BREAD)))
        plate = str(rng.choice(list(PLATE_COLORS)))
        instruction = "Put all the breadsticks from the plate into the microwave, then close the microwave."
        return EpisodeSpec(instruction, dict(count=counts[ci], bread=bread, plate=plate,
                                             offsets=rng.uniform(-0.004, 0.004, max(counts)).tolist()),
                           memory_value=counts[ci], memory_class=ci)

    def apply_episode(self, spec):
        self._reset_set(spec.params["offsets"])
        rgba = BREAD[spec.params["bread"]][2]
        for name in self.items():
            for g in self.objects[name].contact_geoms + self.objects[name].visual_geoms:
                self.sim.model.geom_rgba[self.sim.model.geom_name2id(g)] = rgba
