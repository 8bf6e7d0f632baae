"""Object-set tasks: move every item of a set from a source to a container, then close its door.

The source and the container sit at the two ends of the counter (y = +0.47 / -0.45), outside the
agent view's field (38 degrees) and out of the eye-in-hand view whenever the arm is back at its home
pose between trips. The count is seen only in the cue window (hovering over the source), so at
home the robot must remember how many items remain. The container (a microwave, a cabinet) opens
toward the robot; its door is hinged on the far (-y) edge, starts open and swings out of the way.
Items go in through the front, side by side, and the task ends when the door is pushed shut: going
back to an empty source (a wrong guess of the count in either direction) fails the episode.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from remembench.kitchen.fixtures import Cabinet, Counter, Microwave, Saucer
from remembench.kitchen.objects import BOWLS, BREAD, PLATES, kind
from remembench.tasks.base import EpisodeSpec, KitchenTaskEnv
from remembench.tasks.layout import COUNTER_X, COUNTER_Y, TOP_Z

HOME = np.array([0.50, 0.0, TOP_Z + 0.17])
HOME_TOL, STILL_MOTION, SETTLE_STEPS = 0.01, 0.0015, 6  # at rest at home: within 1 cm, < 1.5 mm per step, 0.3 s
SOURCE_XY = (0.45, 0.47)
PLATE_COLORS = {"white": (0.95, 0.95, 0.93, 1), "blue": (0.35, 0.50, 0.80, 1), "cream": (0.93, 0.87, 0.70, 1)}
CLOSED = 0.05  # a door swung open less than this (rad) counts as shut
DECISION_OPEN = 0.5  # decision steps need the door still well open
# Clearances inside the container, from the cavity's side walls to an item's centre: the Panda hand is 21 cm
# wide across its fingers (and the forearm slants in over the robot-side wall's front edge).
CLEAR_FAR, CLEAR_NEAR = 0.13, 0.13
# The container stands at the -y end turned toward the robot (its opening faces the arm's shoulder, so the
# forearm follows the hand in); its robot-side front corner is anchored here, wider variants grow away from it.
CONTAINER_CORNER, CONTAINER_YAW, CONTAINER_DEPTH = (0.64, -0.22), -0.45, 0.30
OPEN_ANGLE = 1.9  # doors start swung out past square (rad), clear of the way in


def container_center(width: float) -> tuple[float, float]:
    c, s = np.cos(CONTAINER_YAW), np.sin(CONTAINER_YAW)
    dx, dy = -CONTAINER_DEPTH / 2, width / 2
    return (CONTAINER_CORNER[0] - (c * dx - s * dy), CONTAINER_CORNER[1] - (s * dx + c * dy))


class ObjectSetTaskEnv(KitchenTaskEnv):
    CATEGORY = "object-set"
    MEMORY_VARIABLE = "items_remaining"
    MEMORY_ERRORS = (("door_shut_too_early", "overreached"),)  # as if none were left / one more
    COUNTS = {"lite": (1, 2), "full": (1, 2, 3)}
    ITEM_PREFIX = "item"
    SOURCE = SOURCE_XY  # centre of the source area (the cue: hover here and count)
    SOURCE_RADIUS = 0.085  # its radius (a plate's rim, a corner of the counter)
    # where the expert parks the base (offset from the work pose) to pick from the source: the full
    # variants' farther slots are out of a parked arm's reach, so it drives there and back
    PICK_BASE_OFFSET: ClassVar[dict[str, tuple[float, float]]] = {"lite": (0.0, 0.0), "full": (0.0, 0.0)}
    FULL_START_SIDES = (1.0,)  # the container's open door reaches into the right-hand aisle: a base driving in from there shuts it
    CLOSE_BASE_OFFSET: ClassVar[dict[str, tuple[float, float]]] = {"lite": (0.0, 0.0), "full": (0.0, 0.0)}  # to shut the door

    def build_scene(self):
        self.add_fixture(Counter("counter", COUNTER_X, COUNTER_Y, TOP_Z))
        self.container = self.add_fixture(self.build_container())
        self.build_source()
        self.build_items()

    def build_container(self):
        raise NotImplementedError

    def build_source(self):
        pass

    @property
    def num_choices(self):
        return len(self.COUNTS[self.variant])

    def items(self) -> list[str]:
        return [f"{self.ITEM_PREFIX}{i}" for i in range(self.spec.params["count"])]

    # --- where things go ---
    @property
    def floor_z(self) -> float:
        """The surface items are put down on inside the container."""
        return self.container.cavity()[4]

    SLOT_PITCH = 0.08  # between items side by side in the container (open fingers must pass the last one)

    def slot_local(self, k: int) -> np.ndarray:
        """Where the k-th item goes in the container (box frame): side by side from the robot-side wall."""
        x0, _, _, y1, _, _ = self.container.cavity()
        return np.array([x0 + 0.055, y1 - CLEAR_NEAR - self.SLOT_PITCH * k])

    @classmethod
    def cavity_width(cls, n: int) -> float:
        return CLEAR_NEAR + cls.SLOT_PITCH * (n - 1) + CLEAR_FAR

    def in_container(self, name: str) -> bool:
        return self.container.contains(self.object_pos(name), z_floor=self.floor_z) and not self.gripper_holding(name)

    def near_source(self, p, radius: float | None = None) -> bool:
        return np.hypot(p[0] - self.SOURCE[0], p[1] - self.SOURCE[1]) < (self.SOURCE_RADIUS if radius is None else radius)

    def at_source(self, name: str) -> bool:
        p = self.object_pos(name)
        return self.near_source(p) and abs(p[2] - TOP_Z) < 0.06

    def moved(self) -> int:
        return sum(self.in_container(n) for n in self.items())

    def remaining(self) -> int:
        return sum(self.at_source(n) for n in self.items())

    def door_angle(self) -> float:
        return self.container.door_angle(self.sim, 0)

    def door_shut(self) -> bool:
        return self.door_angle() < CLOSED

    def task_step(self):
        p = np.array(self.sim.data.get_site_xpos("gripper0_right_grip_site"))
        # decisions wait until the hand has come to rest at home (its approach no longer shows where it came from)
        still = self._last_eef is not None and np.linalg.norm(p - self._last_eef) < STILL_MOTION
        self.home_still = self.home_still + 1 if still and np.linalg.norm(p - HOME) < HOME_TOL else 0
        self._last_eef = p
        # reaching down to a source with none of the items left is a wrong guess of the count: it fails the episode
        # (not while holding one: lifting the last item takes it out of the count before the hand is up)
        if self.near_source(p) and p[2] < TOP_Z + 0.06 and self.remaining() == 0 and not self.holding_any():
            self.overreached = True

    def extra_success(self) -> bool:
        return True

    def milestones(self):
        moved, n = self.moved(), len(self.items())
        shut = moved >= 1 and self.door_shut()
        return {"first_item_in": moved >= 1, "all_items_in": moved == n,
                "door_shut_with_all_in": shut and moved == n,
                "door_shut_too_early": shut and moved < n,  # as if none were left
                "overreached": self.overreached}  # reached for one more when none were left

    def is_success(self):
        return (not self.overreached and all(self.in_container(n) for n in self.items()) and self.door_shut()
                and self.extra_success())

    def at_home(self) -> bool:
        return np.linalg.norm(self.sim.data.get_site_xpos("gripper0_right_grip_site") - HOME) < 0.03

    def cue_window(self):
        p = self.sim.data.get_site_xpos("gripper0_right_grip_site")
        return bool(self.near_source(p, 0.06) and self.remaining() > 0
                    and self.moved() == 0)

    def decision_step(self):
        # back home after a trip, door still open: neither the source nor the container's inside is in view
        return (self.moved() >= 1 and self.home_still >= SETTLE_STEPS and self.door_angle() > DECISION_OPEN
                and not self.holding_any())

    def holding_any(self) -> bool:
        return any(self.gripper_holding(n) for n in self.items())

    def memory_needed(self):
        # any agent: at least one item is in, the door still open and the hand out of the container, away from the source
        p = self.sim.data.get_site_xpos("gripper0_right_grip_site")
        away = not self.near_source(p, self.SOURCE_RADIUS + 0.1) and not self.container.contains(p)
        return self.moved() >= 1 and self.door_angle() > DECISION_OPEN and away and not self.holding_any()

    def memory_now(self):
        return self.remaining()

    def memory_class_now(self):
        return min(self.remaining(), self.num_choices - 1)

    def sample_count(self, rng) -> tuple[int, int]:
        counts = self.COUNTS[self.variant]
        ci = int(rng.integers(len(counts))) if self.forced_memory is None else int(self.forced_memory)
        return counts[ci], ci

    def _open_container(self):
        self.overreached = False
        self.home_still, self._last_eef = 0, None
        if isinstance(self.container, Microwave):
            self.container.set_open(self.sim)
        else:
            self.container.set_door_angle(self.sim, 0, OPEN_ANGLE)

    def _colour(self, name: str, rgba) -> None:
        obj = self.objects[name]
        for g in obj.contact_geoms + obj.visual_geoms:
            if not g.endswith("inner_vis"):
                self.sim.model.geom_rgba[self.sim.model.geom_name2id(g)] = rgba


class MicrowaveBreadsticks(ObjectSetTaskEnv):
    """All breadsticks from the plate into the microwave (in through its open door), then push the door shut."""

    TASK = "MicrowaveBreadsticks"
    HORIZONS = {"lite": 800, "full": 1300}
    DESCRIPTION = "Move every breadstick from the plate into the microwave, then close the microwave door."
    ITEM_PREFIX = "breadstick"

    SLOT_PITCH = 0.072  # breadsticks are 3.2 cm wide
    # full: the door starts latched shut and the robot opens it with the button, from a base parked this far
    # right (in front of the panel; from the work pose the elbow meets the microwave's top edge first)
    PRESS_BASE_OFFSET = (0.0, -0.40)

    @property
    def starts_closed(self) -> bool:
        return self.variant == "full"

    def build_container(self):
        panel = 0.06
        width = self.cavity_width(max(self.COUNTS[self.variant])) + 0.03 + panel
        return Microwave("microwave", container_center(width), width=width, depth=CONTAINER_DEPTH, height=0.38,
                         top_z=TOP_Z, yaw=CONTAINER_YAW, panel=panel, open_angle=OPEN_ANGLE, max_angle=OPEN_ANGLE + 0.2,
                         button_reach=0.03 if self.variant == "full" else 0.0)  # full: the robot presses it

    def build_source(self):
        if self.variant == "full":  # three breadsticks side by side need a bigger plate
            self.SOURCE_RADIUS = 0.11
        self.plate = self.add_fixture(Saucer("plate", (*SOURCE_XY, TOP_Z), radius=self.SOURCE_RADIUS))

    def build_items(self):
        for i in range(max(self.COUNTS[self.variant])):
            self.add_object(f"breadstick{i}", kind(BREAD, "breadstick"), density=400)

    def on_plate(self, name: str) -> bool:
        return self.plate.contains(self.object_pos(name))

    def sample_episode(self, rng):
        count, ci = self.sample_count(rng)
        counts = self.COUNTS[self.variant]
        bread = str(rng.choice(list(BREAD)))
        plate = str(rng.choice(list(PLATE_COLORS)))
        instruction = "Put all the breadsticks from the plate into the microwave, then close the microwave."
        if self.starts_closed:
            instruction = "Open the microwave, put all the breadsticks from the plate into it, then close it."
        # Where the plate sits varies, and the breadstick taken first lies left or right of the plate's centre at
        # random, in the same two places whatever the count: the first trip (and the faint trace it leaves in the
        # robot's state, e.g. the parked base's creep) is then alike for every count.
        return EpisodeSpec(instruction, dict(count=count, bread=bread, plate=plate,
                                             plate_xy=(np.array(SOURCE_XY) + rng.uniform(-0.015, 0.015, 2)).tolist(),
                                             side=int(rng.choice([-1, 1])), row_dx=float(rng.uniform(-0.012, 0.012)),
                                             offsets=rng.uniform(-0.004, 0.004, max(counts)).tolist(),
                                             yaws=rng.uniform(-0.15, 0.15, max(counts)).tolist()),
                           memory_value=count, memory_class=ci)

    def apply_episode(self, spec):
        self._open_container()
        if self.starts_closed:
            self.container.set_closed(self.sim)
        first = 0.035 * (max(self.COUNTS[self.variant]) - 1)  # the row of the largest count, centred on the plate
        px, py = spec.params["plate_xy"]
        self.plate.pos = (px, py, TOP_Z)
        self.set_body_pos("plate", self.plate.pos)
        for i, name in enumerate(self.items()):  # 7 cm apart: open fingers around one clear the next
            dy = spec.params["side"] * (first - 0.07 * i) + spec.params["offsets"][i]
            self.place_object(name, (px + spec.params["row_dx"], py + dy), TOP_Z + 0.006,
                              yaw=spec.params["yaws"][i] * 0.2)
        gids = [self.sim.model.geom_name2id("plate_base")] + [self.sim.model.geom_name2id(f"plate_rim{k}")
                                                             for k in range(12)]
        self.sim.model.geom_rgba[gids] = PLATE_COLORS[spec.params["plate"]]
        for name in self.items():
            self._colour(name, BREAD[spec.params["bread"]][2])


class RelocateBowls(ObjectSetTaskEnv):
    """All and only the bowls from a corner of the counter, among distractor plates, onto the cabinet's shelf;
    then push the cabinet door shut."""

    TASK = "RelocateBowls"
    HORIZONS = {"lite": 900, "full": 1400}
    DESCRIPTION = "Move every bowl (not the plates) into the cabinet, then close the cabinet door."
    ITEM_PREFIX = "bowl"
    NUM_PLATES = 2
    PICK_BASE_OFFSET = {"lite": (0.0, 0.0), "full": (0.0, 0.22)}
    CLOSE_BASE_OFFSET = {"lite": (0.0, 0.0), "full": (0.0, -0.22)}  # the wider full cabinet's door swings far right
    # the corner's slots, front row first; bowls and plates are dealt to them at random. The inner column is just
    # outside the agent view's field (19 degrees off its axis) at the height of a bowl's rim, even after jitter:
    # a bowl or plate seen at the edge of the picture at home would tell how many are left.
    SLOTS = {"lite": ((0.42, 0.515), (0.42, 0.61), (0.51, 0.515), (0.51, 0.61)),
             "full": ((0.42, 0.515), (0.42, 0.61), (0.51, 0.515), (0.51, 0.61), (0.60, 0.515), (0.60, 0.61))}

    def __init__(self, variant: str = "lite", horizon: int | None = None):
        xs, ys = zip(*self.SLOTS[variant]) if variant in self.SLOTS else ((0.5,), (0.47,))
        self.SOURCE = ((min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2)
        self.SOURCE_RADIUS = float(np.hypot(max(xs) - self.SOURCE[0], max(ys) - self.SOURCE[1])) + 0.04
        super().__init__(variant, horizon)

    SLOT_PITCH = 0.09  # bowls are 6 cm across

    def build_container(self):
        width = self.cavity_width(max(self.COUNTS[self.variant])) + 0.02
        return Cabinet("cabinet", container_center(width), width=width, depth=CONTAINER_DEPTH, height=0.44,
                       shelf_z=0.05, top_z=TOP_Z, yaw=CONTAINER_YAW, doors=1, max_angle=OPEN_ANGLE + 0.2)

    @property
    def floor_z(self):
        return self.container.shelf_top

    def build_items(self):
        self.bowl_kinds = list(BOWLS)
        for i in range(max(self.COUNTS[self.variant])):
            for b in BOWLS:  # one pooled object per bowl type and slot: the episode picks which are used
                self.add_object(self._bowl_obj(i, b), kind(BOWLS, b), density=500)
        for j in range(self.NUM_PLATES):
            for p in PLATES:
                self.add_object(self._plate_obj(j, p), kind(PLATES, p), density=500)

    @staticmethod
    def _bowl_obj(i, b):
        return f"bowl{i}_{b.split()[0]}"

    @staticmethod
    def _plate_obj(j, p):
        return f"plate{j}_{p.split()[0]}"

    def items(self):
        return [self._bowl_obj(i, b) for i, b in enumerate(self.spec.params["bowls"])]

    def plates(self):
        return [self._plate_obj(j, p) for j, p in enumerate(self.spec.params["plates"])]

    def extra_success(self):
        # "only the bowls": no plate has left the counter corner
        return all(self.at_source(n) for n in self.plates())

    def milestones(self):
        return {**super().milestones(), "plate_moved": not self.extra_success()}

    def sample_episode(self, rng):
        count, ci = self.sample_count(rng)
        bowls = [str(rng.choice(list(BOWLS))) for _ in range(count)]
        plates = [str(rng.choice(list(PLATES))) for _ in range(self.NUM_PLATES)]
        slots = self.SLOTS[self.variant]
        order = rng.permutation(len(slots))[:count + self.NUM_PLATES].tolist()
        jitter = rng.uniform(-0.008, 0.008, (count + self.NUM_PLATES, 2)).tolist()
        instruction = "Put all the bowls into the cabinet, leave the plates where they are, then close the cabinet."
        return EpisodeSpec(instruction, dict(count=count, bowls=bowls, plates=plates, slots=order, jitter=jitter),
                           memory_value=count, memory_class=ci)

    def apply_episode(self, spec):
        self._open_container()
        slots = self.SLOTS[self.variant]
        names = self.items() + self.plates()
        for k, name in enumerate(names):
            xy = np.array(slots[spec.params["slots"][k]]) + spec.params["jitter"][k]
            self.place_object(name, xy, TOP_Z)
