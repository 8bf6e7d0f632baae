"""Kitchen fixtures built from MJCF primitives.

Every fixture adds its bodies to the arena's worldbody in ``build`` and, after the simulation
exists, resolves its joints in ``bind``. States (knob on, water on, drawer open, door open) are
read from joint positions with thresholds, as RoboCasa's fixtures do; soft joint limits let
joints overshoot a little, so never compare for equality.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from remembench.kitchen import mjcf

COUNTER_RGBA = (0.82, 0.78, 0.70, 1)
CABINET_RGBA = (0.45, 0.33, 0.22, 1)
STEEL_RGBA = (0.65, 0.67, 0.70, 1)
DARK_RGBA = (0.12, 0.12, 0.13, 1)


class Fixture:
    """A named piece of kitchen furniture; subclasses add geometry and joint-state readers."""

    name: str

    def build(self, worldbody: ET.Element) -> None:
        raise NotImplementedError

    def bind(self, sim) -> None:
        """Resolve joint addresses once the MuJoCo model is compiled."""

    def state(self, sim) -> dict:
        return {}

    def _qpos_adr(self, sim, joint_name: str) -> int:
        return int(sim.model.get_joint_qpos_addr(joint_name))


@dataclass
class Counter(Fixture):
    """A counter run: cabinet body with a top slab; optionally a rectangular hole for a sink."""

    name: str
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    top_z: float = 0.90
    hole: tuple[float, float, float, float] | None = None  # x0, x1, y0, y1 of a sink opening
    hole_depth: float = 0.16
    slab: float = 0.04

    def build(self, worldbody):
        x0, x1 = self.x_range
        y0, y1 = self.y_range
        root = mjcf.body(worldbody, self.name, pos=(0, 0, 0))
        z_slab = self.top_z - self.slab / 2
        if self.hole is None:
            self._slab(root, "top", x0, x1, y0, y1, z_slab)
            mjcf.box(root, f"{self.name}_cabinet", ((x0 + x1) / 2, (y0 + y1) / 2, (self.top_z - self.slab) / 2),
                     ((x1 - x0) / 2, (y1 - y0) / 2, (self.top_z - self.slab) / 2), CABINET_RGBA)
            return
        hx0, hx1, hy0, hy1 = self.hole
        # the slab around the hole: two side runs, a front strip and a back strip
        self._slab(root, "left", x0, x1, hy1, y1, z_slab)
        self._slab(root, "right", x0, x1, y0, hy0, z_slab)
        self._slab(root, "front", x0, hx0, hy0, hy1, z_slab)
        self._slab(root, "back", hx1, x1, hy0, hy1, z_slab)
        cab_top = self.top_z - self.hole_depth - 0.02
        mjcf.box(root, f"{self.name}_cabinet", ((x0 + x1) / 2, (y0 + y1) / 2, cab_top / 2),
                 ((x1 - x0) / 2, (y1 - y0) / 2, cab_top / 2), CABINET_RGBA)
        # cabinet sides up to the slab outside the hole, so the hole does not look like a tunnel
        for tag, (ya, yb) in {"l": (hy1, y1), "r": (y0, hy0)}.items():
            mjcf.box(root, f"{self.name}_cab_{tag}", ((x0 + x1) / 2, (ya + yb) / 2, (cab_top + z_slab) / 2),
                     ((x1 - x0) / 2, (yb - ya) / 2, (z_slab - cab_top) / 2), CABINET_RGBA, collide=False)

    def _slab(self, root, tag, xa, xb, ya, yb, z):
        if xb - xa <= 1e-6 or yb - ya <= 1e-6:
            return
        mjcf.box(root, f"{self.name}_{tag}", ((xa + xb) / 2, (ya + yb) / 2, z),
                 ((xb - xa) / 2, (yb - ya) / 2, self.slab / 2), COUNTER_RGBA, friction="1 0.005 0.0001")


@dataclass
class LeverKnob(Fixture):
    """A lever that tips sideways about the x axis; it stays where it is released (a natural latch).

    Angle 0 is upright against its lower limit (off); pushing the top toward -y raises the angle.
    """

    name: str
    pos: tuple[float, float, float]
    length: float = 0.07
    rgba: tuple = DARK_RGBA
    on_threshold: float = 0.3
    max_angle: float = 0.6
    _adr: int = field(default=-1, init=False, repr=False)

    def build(self, worldbody):
        mjcf.box(worldbody, f"{self.name}_mount", (self.pos[0], self.pos[1], self.pos[2] + 0.006),
                 (0.02, 0.025, 0.006), STEEL_RGBA)
        lever = mjcf.body(worldbody, f"{self.name}_lever", pos=(self.pos[0], self.pos[1], self.pos[2] + 0.014))
        mjcf.inertial(lever, 0.05, (0.01, 0.01, self.length / 2), pos=(0, 0, self.length / 2))
        mjcf.joint(lever, f"{self.name}_joint", "hinge", (1, 0, 0), (0.0, self.max_angle), damping=0.01,
                   frictionloss=0.02, armature=0.001)  # light: the OSC pushes with only a few N; rests on its limits
        # the capsule's rounded end clears the mount by 2 mm: overlapping parts would rub (a hidden brake)
        mjcf.geom(lever, f"{self.name}_handle", "capsule", (0, 0, 0.01 + self.length / 2),
                  (0.008, self.length / 2 - 0.008), self.rgba)

    def bind(self, sim):
        self._adr = self._qpos_adr(sim, f"{self.name}_joint")

    def angle(self, sim) -> float:
        return float(sim.data.qpos[self._adr])

    def is_on(self, sim) -> bool:
        return self.angle(sim) > self.on_threshold

    def set_angle(self, sim, angle: float) -> None:
        sim.data.qpos[self._adr] = angle

    def tip_pos(self, sim) -> np.ndarray:
        """World position of the lever's top (where a finger pushes it)."""
        return sim.data.get_body_xpos(f"{self.name}_lever") + self._rot(self.angle(sim)) @ np.array([0, 0, self.length + 0.01])

    @staticmethod
    def _rot(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    def state(self, sim):
        return {f"{self.name}_on": self.is_on(sim), f"{self.name}_angle": self.angle(sim)}


@dataclass
class Sink(Fixture):
    """A basin sunk into a counter hole, with a faucet whose lever turns the water on."""

    name: str
    center: tuple[float, float]  # x, y of the basin centre
    half: tuple[float, float] = (0.13, 0.15)  # half extents of the opening (x, y)
    top_z: float = 0.90
    depth: float = 0.14
    water_on_at_start: bool = False
    lever: LeverKnob = field(init=False)

    def __post_init__(self):
        cx, cy = self.center
        self.lever = LeverKnob(f"{self.name}_faucet", (cx + self.half[0] + 0.05, cy + self.half[1] - 0.02, self.top_z),
                               length=0.06, rgba=STEEL_RGBA)

    @property
    def hole(self):
        cx, cy = self.center
        return (cx - self.half[0], cx + self.half[0], cy - self.half[1], cy + self.half[1])

    @property
    def bottom_z(self) -> float:
        return self.top_z - self.depth

    def build(self, worldbody):
        cx, cy = self.center
        hx, hy = self.half
        root = mjcf.body(worldbody, self.name, pos=(cx, cy, 0))
        t, zb = 0.01, self.bottom_z
        mjcf.box(root, f"{self.name}_bottom", (0, 0, zb - t), (hx, hy, t), STEEL_RGBA, friction="1 0.005 0.0001")
        zc = (zb + self.top_z) / 2
        dz = (self.top_z - zb) / 2
        mjcf.box(root, f"{self.name}_wall_front", (-hx + t, 0, zc), (t, hy, dz), STEEL_RGBA)
        mjcf.box(root, f"{self.name}_wall_back", (hx - t, 0, zc), (t, hy, dz), STEEL_RGBA)
        mjcf.box(root, f"{self.name}_wall_left", (0, hy - t, zc), (hx, t, dz), STEEL_RGBA)
        mjcf.box(root, f"{self.name}_wall_right", (0, -hy + t, zc), (hx, t, dz), STEEL_RGBA)
        # faucet: a post behind the basin and a spout over it; the water is a visual-only column
        # the spout reaches only over the back of the basin, so a hand lowering into the front half passes it
        h, x_end = 0.25, hx - 0.03
        mjcf.geom(root, f"{self.name}_post", "cylinder", (hx + 0.05, 0, self.top_z + h / 2), (0.015, h / 2), STEEL_RGBA)
        mjcf.box(root, f"{self.name}_spout", ((hx + 0.05 + x_end) / 2, 0, self.top_z + h), ((hx + 0.05 - x_end) / 2 + 0.012, 0.012, 0.012),
                 STEEL_RGBA)
        mjcf.geom(root, f"{self.name}_water", "cylinder", (x_end, 0, (self.top_z + h - 0.015 + zb) / 2),
                  (0.008, (self.top_z + h - 0.015 - zb) / 2), (0.3, 0.55, 1.0, 0.0), collide=False)
        self.lever.build(worldbody)

    def bind(self, sim):
        self.lever.bind(sim)
        self._water_gid = sim.model.geom_name2id(f"{self.name}_water")

    def water_on(self, sim) -> bool:
        return self.lever.is_on(sim)

    def update_visuals(self, sim) -> None:
        sim.model.geom_rgba[self._water_gid, 3] = 0.7 if self.water_on(sim) else 0.0

    def contains(self, pos) -> bool:
        x0, x1, y0, y1 = self.hole
        return x0 < pos[0] < x1 and y0 < pos[1] < y1 and self.bottom_z - 0.01 < pos[2] < self.top_z + 0.02

    def state(self, sim):
        return {"water_on": self.water_on(sim), **self.lever.state(sim)}


@dataclass
class Stove(Fixture):
    """A cooktop on the counter: burners (flame rings light up when on) and one lever knob per burner."""

    name: str
    center: tuple[float, float]
    burner_offsets: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    top_z: float = 0.90
    knobs: list = field(init=False)

    def __post_init__(self):
        cx, cy = self.center
        # knobs sit on a strip at the front edge of the cooktop, one in line with each burner
        self.knobs = [LeverKnob(f"{self.name}_knob{i}", (cx - 0.17, cy + dy, self.top_z + 0.01))
                      for i, (dx, dy) in enumerate(self.burner_offsets)]

    def burner_pos(self, i: int) -> np.ndarray:
        dx, dy = self.burner_offsets[i]
        return np.array([self.center[0] + dx, self.center[1] + dy, self.top_z + 0.014])

    def build(self, worldbody):
        cx, cy = self.center
        ys = [dy for _, dy in self.burner_offsets]
        half_y = max(0.16, (max(ys) - min(ys)) / 2 + 0.14)
        root = mjcf.body(worldbody, self.name, pos=(cx, cy + (max(ys) + min(ys)) / 2, 0))
        mjcf.box(root, f"{self.name}_top", (0, 0, self.top_z + 0.005), (0.21, half_y, 0.005), DARK_RGBA,
                 friction="1 0.005 0.0001")
        for i in range(len(self.burner_offsets)):
            p = self.burner_pos(i)
            b = mjcf.body(worldbody, f"{self.name}_burner{i}", pos=p)
            mjcf.geom(b, f"{self.name}_burner{i}_plate", "cylinder", (0, 0, 0), (0.075, 0.004), (0.25, 0.25, 0.26, 1),
                      friction="1 0.005 0.0001")
            mjcf.geom(b, f"{self.name}_burner{i}_flame", "cylinder", (0, 0, 0.0045), (0.06, 0.0008),
                      (1.0, 0.25, 0.05, 0.0), collide=False)
        for knob in self.knobs:
            knob.build(worldbody)

    def bind(self, sim):
        for k in self.knobs:
            k.bind(sim)
        self._flame_gids = [sim.model.geom_name2id(f"{self.name}_burner{i}_flame")
                            for i in range(len(self.burner_offsets))]

    def burner_on(self, sim, i: int) -> bool:
        return self.knobs[i].is_on(sim)

    def update_visuals(self, sim) -> None:
        for i, gid in enumerate(self._flame_gids):
            sim.model.geom_rgba[gid, 3] = 1.0 if self.burner_on(sim, i) else 0.0

    def state(self, sim):
        out = {}
        for i, k in enumerate(self.knobs):
            out[f"burner{i}_on"] = k.is_on(sim)
            out[f"knob{i}_angle"] = k.angle(sim)
        return out


@dataclass
class DrawerUnit(Fixture):
    """A low cabinet standing on the counter with drawers side by side that slide toward the robot (-x)."""

    name: str
    center: tuple[float, float]
    num_drawers: int = 3
    drawer_width: float = 0.14
    inner_depth: float = 0.16
    inner_height: float = 0.07
    top_z: float = 0.90
    travel: float = 0.15
    open_threshold: float = 0.06
    _adrs: list = field(default_factory=list, init=False, repr=False)

    def drawer_center_y(self, i: int) -> float:
        return self.center[1] + (i - (self.num_drawers - 1) / 2) * (self.drawer_width + 0.02)

    def build(self, worldbody):
        cx, cy = self.center
        w, d, h, t = self.drawer_width, self.inner_depth, self.inner_height, 0.008
        total_w = self.num_drawers * (w + 0.02) + 0.01
        z0 = self.top_z
        case = mjcf.body(worldbody, f"{self.name}_case", pos=(cx, cy, z0))
        hx = d / 2 + 0.02
        mjcf.box(case, f"{self.name}_case_top", (0, 0, h + 0.025), (hx, total_w / 2, t), CABINET_RGBA)
        mjcf.box(case, f"{self.name}_case_back", (hx - t, 0, (h + 0.025) / 2), (t, total_w / 2, (h + 0.025) / 2),
                 CABINET_RGBA)
        for j in range(self.num_drawers + 1):
            y = (j - self.num_drawers / 2) * (w + 0.02)
            mjcf.box(case, f"{self.name}_case_div{j}", (0, y, (h + 0.025) / 2), (hx, 0.005, (h + 0.025) / 2),
                     CABINET_RGBA)
        for i in range(self.num_drawers):
            y = self.drawer_center_y(i)
            dr = mjcf.body(worldbody, f"{self.name}_drawer{i}", pos=(cx, y, z0 + 0.004))
            mjcf.inertial(dr, 0.4, (d / 2, w / 2, h / 2), pos=(0, 0, h / 2))
            mjcf.joint(dr, f"{self.name}_drawer{i}_joint", "slide", (1, 0, 0), (-self.travel, 0.0), damping=5.0,
                       frictionloss=0.5, armature=0.01)
            rgba = (0.93, 0.93, 0.90, 1)
            mjcf.box(dr, f"{self.name}_drawer{i}_bottom", (0, 0, 0.002), (d / 2, w / 2 - 0.002, 0.003), rgba,
                     friction="1 0.005 0.0001")
            mjcf.box(dr, f"{self.name}_drawer{i}_front", (-d / 2 - t, 0, h / 2 + 0.006), (t, w / 2 + 0.003, h / 2 + 0.006),
                     CABINET_RGBA)
            mjcf.box(dr, f"{self.name}_drawer{i}_back", (d / 2 - t / 2, 0, h / 2), (t / 2, w / 2 - 0.002, h / 2), rgba)
            for s, tag in ((1, "l"), (-1, "r")):
                mjcf.box(dr, f"{self.name}_drawer{i}_side{tag}", (0, s * (w / 2 - 0.004), h / 2), (d / 2, 0.003, h / 2),
                         rgba)
            # a bar handle standing 5 cm off the front: closed fingers hook behind it to pull
            hb = -d / 2 - 2 * t - 0.05
            mjcf.box(dr, f"{self.name}_drawer{i}_handle", (hb, 0, h / 2 + 0.01), (0.006, 0.035, 0.006), STEEL_RGBA)
            face = -d / 2 - 2 * t  # outer face of the front panel
            for s in (1, -1):
                mjcf.box(dr, f"{self.name}_drawer{i}_hpost{s}", ((face + hb) / 2, s * 0.03, h / 2 + 0.01),
                         ((face - hb) / 2, 0.004, 0.004), STEEL_RGBA)

    def bind(self, sim):
        self._adrs = [self._qpos_adr(sim, f"{self.name}_drawer{i}_joint") for i in range(self.num_drawers)]

    def opening(self, sim, i: int) -> float:
        """How far drawer i is pulled out (m, >= 0)."""
        return -float(sim.data.qpos[self._adrs[i]])

    def is_open(self, sim, i: int) -> bool:
        return self.opening(sim, i) > self.open_threshold

    def set_opening(self, sim, i: int, opening: float) -> None:
        sim.data.qpos[self._adrs[i]] = -opening

    def handle_pos(self, sim, i: int) -> np.ndarray:
        return np.array(sim.data.get_geom_xpos(f"{self.name}_drawer{i}_handle"))

    def inside_pos(self, sim, i: int) -> np.ndarray:
        return np.array(sim.data.get_body_xpos(f"{self.name}_drawer{i}")) + np.array([0, 0, 0.01])

    def contains(self, sim, i: int, pos) -> bool:
        c = self.inside_pos(sim, i)
        return (abs(pos[0] - c[0]) < self.inner_depth / 2 and abs(pos[1] - c[1]) < self.drawer_width / 2
                and c[2] - 0.02 < pos[2] < c[2] + self.inner_height + 0.03)

    def state(self, sim):
        return {f"drawer{i}_open": self.is_open(sim, i) for i in range(self.num_drawers)} | {
            f"drawer{i}_opening": self.opening(sim, i) for i in range(self.num_drawers)}


@dataclass
class Saucer(Fixture):
    """A flat dish with a low rim, fixed to the counter (a target area that looks like tableware)."""

    name: str
    pos: tuple[float, float, float]
    radius: float = 0.07
    rgba: tuple = (0.95, 0.95, 0.93, 1)

    def build(self, worldbody):
        b = mjcf.body(worldbody, self.name, pos=self.pos)
        mjcf.geom(b, f"{self.name}_base", "cylinder", (0, 0, 0.003), (self.radius, 0.003), self.rgba,
                  friction="1 0.005 0.0001")
        n = 12
        for k in range(n):
            a = 2 * np.pi * k / n
            mjcf.box(b, f"{self.name}_rim{k}", (self.radius * np.cos(a), self.radius * np.sin(a), 0.008),
                     (0.004, self.radius * np.pi / n, 0.005), self.rgba, euler=f"0 0 {a:.4f}")

    def contains(self, pos) -> bool:
        return np.hypot(pos[0] - self.pos[0], pos[1] - self.pos[1]) < self.radius and abs(pos[2] - self.pos[2]) < 0.06


@dataclass
class _DoorBox(Fixture):
    """A box standing on the counter, open at its front, with hinged doors.

    Geometry is written in the box's own frame: origin at the footprint centre, +x from the front
    (the opening) to the back, turned by ``yaw`` about z in the world so that the opening can face the
    robot. A door hinged on the box's -y edge swings out and away to -y (a positive angle about +z); one
    hinged on the +y edge swings the mirror way. At 90 degrees a door lies along -x beside the opening,
    its outer face (the face that looks at the robot when closed) turned away from the box, so the opening
    is clear and the door is shut by pushing that face back along its arc (``push_point``).
    Doors stop on their joint limit at 0 with a 2 mm gap to the front, so closed doors never rub the box.
    """

    name: str
    center: tuple[float, float]  # world x, y of the footprint centre
    width: float = 0.30  # along the box's y
    depth: float = 0.30  # along the box's x
    height: float = 0.32
    top_z: float = 0.90  # the counter top it stands on
    yaw: float = 0.0  # rad; 0: the opening faces -x (the robot)
    wall: float = 0.01
    door_thickness: float = 0.015
    max_angle: float = 1.75
    open_threshold: float = 0.3
    rgba: tuple = CABINET_RGBA
    inner_rgba: tuple = (0.80, 0.78, 0.74, 1)
    door_rgba: tuple = CABINET_RGBA
    _door_adrs: list = field(default_factory=list, init=False, repr=False)

    # --- frames ---
    def _rot(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s], [s, c]])

    def to_world(self, xy_local) -> np.ndarray:
        """World xy of a point given in the box's frame."""
        return np.asarray(self.center, float) + self._rot() @ np.asarray(xy_local, float)

    def to_local(self, pos) -> np.ndarray:
        """The box-frame xy of a world position."""
        return self._rot().T @ (np.asarray(pos, float)[:2] - np.asarray(self.center, float))

    def _quat(self) -> tuple:
        return (np.cos(self.yaw / 2), 0.0, 0.0, np.sin(self.yaw / 2))

    # --- geometry (box frame) ---
    def door_spans(self) -> list[tuple[float, float]]:
        """(hinge y, signed width) per door in the box frame: the door runs from its hinge toward +y if positive."""
        raise NotImplementedError

    def cavity(self) -> tuple[float, float, float, float, float, float]:
        """x0, x1, y0, y1 (box frame), z0, z1 (world) of the open space inside, above the floor slab."""
        d, w, t = self.depth, self.width, self.wall
        return (-d / 2 + t, d / 2 - t, -w / 2 + t, w / 2 - t, self.top_z + t, self.top_z + self.height - t)

    def build(self, worldbody):
        d, w, h, t = self.depth, self.width, self.height, self.wall
        root = mjcf.body(worldbody, self.name, pos=(*self.center, self.top_z), quat=self._quat())
        mjcf.box(root, f"{self.name}_floor", (0, 0, t / 2), (d / 2, w / 2, t / 2), self.inner_rgba,
                 friction="1 0.005 0.0001")
        mjcf.box(root, f"{self.name}_roof", (0, 0, h - t / 2), (d / 2, w / 2, t / 2), self.rgba)
        mjcf.box(root, f"{self.name}_back", (d / 2 - t / 2, 0, h / 2), (t / 2, w / 2, h / 2 - t), self.inner_rgba)
        for s, tag in ((1, "l"), (-1, "r")):
            mjcf.box(root, f"{self.name}_side{tag}", (0, s * (w / 2 - t / 2), h / 2), (d / 2, t / 2, h / 2 - t), self.rgba)
        self.build_inside(root)
        for i, (hinge_y, span) in enumerate(self.door_spans()):
            self._build_door(worldbody, i, hinge_y, span)

    def build_inside(self, root: ET.Element) -> None:
        pass

    def _hinge_local(self, i: int) -> np.ndarray:
        # on the door's inner face: an open door then lies wholly outside the opening's span
        return np.array([-self.depth / 2 - 0.002, self.door_spans()[i][0]])

    def _build_door(self, worldbody, i, hinge_y, span):
        td, h = self.door_thickness, self.height
        s = 1.0 if span > 0 else -1.0
        wd = abs(span)
        # the body sits on the hinge line, at the door's inner face; the slab stands 2 mm off the box front
        door = mjcf.body(worldbody, f"{self.name}_door{i}", pos=(*self.to_world(self._hinge_local(i)), self.top_z + 0.004),
                         quat=self._quat())
        mjcf.inertial(door, 0.4, (td / 2, wd / 2, h / 2), pos=(-td / 2, s * wd / 2, h / 2))
        mjcf.joint(door, f"{self.name}_door{i}_joint", "hinge", (0, 0, s), (0.0, self.max_angle), damping=0.15,
                   frictionloss=0.01, armature=0.002, **self.door_spring())
        mjcf.box(door, f"{self.name}_door{i}_slab", (-td / 2, s * wd / 2, (h - 0.006) / 2),
                 (td / 2, wd / 2 - 0.002, (h - 0.006) / 2), self.door_rgba, friction="1 0.005 0.0001")
        self.decorate_door(door, i, s, wd)

    def door_spring(self) -> dict:
        return {}

    def decorate_door(self, door: ET.Element, i: int, s: float, wd: float) -> None:
        # a bar handle near the free edge (visual only: it must not snag the pushing fingers)
        mjcf.box(door, f"{self.name}_door{i}_handle", (-self.door_thickness - 0.012, s * (wd - 0.035), self.height / 2),
                 (0.006, 0.006, 0.05),
                 STEEL_RGBA, collide=False)

    def bind(self, sim):
        self._door_adrs = [self._qpos_adr(sim, f"{self.name}_door{i}_joint") for i in range(len(self.door_spans()))]
        self._door_dofs = [int(sim.model.get_joint_qvel_addr(f"{self.name}_door{i}_joint")) for i in range(self.num_doors)]

    # --- state readers (from the hinge joints) ---
    @property
    def num_doors(self) -> int:
        return len(self.door_spans())

    def door_angle(self, sim, i: int = 0) -> float:
        """How far door i has swung open (rad, >= 0 up to soft-limit overshoot)."""
        return float(sim.data.qpos[self._door_adrs[i]])

    def is_open(self, sim, i: int = 0) -> bool:
        return self.door_angle(sim, i) > self.open_threshold

    def set_door_angle(self, sim, i: int, angle: float) -> None:
        sim.data.qpos[self._door_adrs[i]] = angle
        sim.data.qvel[self._door_dofs[i]] = 0.0

    # --- where to act (world) ---
    def front_point(self, y_local: float, standoff: float) -> np.ndarray:
        """World xy ``standoff`` in front of the opening, across from box-frame y ``y_local``."""
        return self.to_world((-self.depth / 2 - standoff, y_local))

    def inside_point(self, x_local: float, y_local: float) -> np.ndarray:
        return self.to_world((x_local, y_local))

    def hinge_xy(self, i: int = 0) -> np.ndarray:
        return self.to_world(self._hinge_local(i))

    def push_point(self, i: int, angle: float, radius: float, clearance: float) -> np.ndarray:
        """World xy of a point ``clearance`` off door i's outer face, ``radius`` from its hinge, with the door at
        ``angle``: where a finger stands to push the door shut (follow it for falling angles)."""
        _, span = self.door_spans()[i]
        s = 1.0 if span > 0 else -1.0
        a = s * angle
        along = np.array([-np.sin(a), np.cos(a)]) * s  # hinge -> free edge
        outer = np.array([-np.cos(a), -np.sin(a)])  # the outer face's normal
        return self.to_world(self._hinge_local(i) + radius * along + (self.door_thickness + clearance) * outer)

    def contains(self, pos, z_floor: float | None = None) -> bool:
        x0, x1, y0, y1, z0, z1 = self.cavity()
        z0 = z0 if z_floor is None else z_floor
        x, y = self.to_local(pos)
        return x0 < x < x1 and y0 < y < y1 and z0 - 0.01 < pos[2] < z1

    def state(self, sim):
        out = {}
        for i in range(self.num_doors):
            out[f"{self.name}_door{i}_angle"] = self.door_angle(sim, i)
            out[f"{self.name}_door{i}_open"] = self.is_open(sim, i)
        return out


@dataclass
class Microwave(_DoorBox):
    """A countertop microwave: a box with one door hinged on its -y edge and a control panel beyond the hinge
    with an "open" push button (a sprung slide joint). The door has a spring that swings it open; a latch
    (the spring's reference angle, switched in ``update``) holds it shut once it has been pushed closed, and a
    press of the button releases it: the door pops open. State is read from the hinge and button joints."""

    width: float = 0.40
    height: float = 0.36
    panel: float = 0.06  # width of the control panel strip (-y end of the front)
    rgba: tuple = (0.90, 0.90, 0.88, 1)
    inner_rgba: tuple = (0.82, 0.83, 0.82, 1)
    door_rgba: tuple = (0.20, 0.21, 0.22, 1)
    open_angle: float = 1.57  # where the released door's spring takes it
    door_stiffness: float = 0.3  # N m / rad: weak enough for the arm to push the door shut against it
    latch_angle: float = 0.05  # a door pushed closer than this latches
    button_travel: float = 0.008
    # how much farther than a flush 1.2 cm the button stands out: a hand pressing a flush button has its wrist
    # against the box's side wall first (the panel is at the box's end)
    button_reach: float = 0.0
    press_threshold: float = 0.004
    _button_adr: int = field(default=-1, init=False, repr=False)
    _swung: bool = field(default=False, init=False, repr=False)

    def door_spans(self):
        y0 = -self.width / 2 + self.panel
        return [(y0, self.width / 2 - y0)]

    def cavity(self):
        x0, x1, _, y1, z0, z1 = super().cavity()
        return x0, x1, -self.width / 2 + self.panel + self.wall, y1, z0, z1

    def door_spring(self):
        return dict(stiffness=f"{self.door_stiffness:.5g}", springref=f"{self.open_angle:.5g}")

    def build_inside(self, root):
        d, h, t = self.depth, self.height, self.wall
        y_panel = -self.width / 2 + self.panel  # box-frame y of the wall between the cavity and the panel
        mjcf.box(root, f"{self.name}_panel_wall", (0, y_panel + t / 2, h / 2), (d / 2, t / 2, h / 2 - t), self.inner_rgba)
        by = (-self.width / 2 + y_panel) / 2
        mjcf.box(root, f"{self.name}_panel", (-d / 2 + 0.01, by, h / 2), (0.01, self.panel / 2 - 0.001, h / 2 - t), DARK_RGBA)
        # the button: a square cap on the panel face that slides in (+x); the box is its parent, so MuJoCo
        # skips their contacts and the cap can sink into the panel
        hx = self.button_half_length
        btn = mjcf.body(root, f"{self.name}_button", pos=(-d / 2 - hx, by, h * 0.35))
        mjcf.inertial(btn, 0.02, (hx, 0.015, 0.015))
        mjcf.joint(btn, f"{self.name}_button_joint", "slide", (1, 0, 0), (0.0, self.button_travel), damping=0.5,
                   stiffness="300", springref="-0.002")
        mjcf.geom(btn, f"{self.name}_button_cap", "box", (0, 0, 0), (hx, 0.016, 0.016), (0.30, 0.75, 0.35, 1))
        mjcf.box(root, f"{self.name}_display", (-d / 2 - 0.001, by, h * 0.75), (0.001, 0.02, 0.012),
                 (0.25, 0.55, 0.85, 1), collide=False)

    def decorate_door(self, door, i, s, wd):
        super().decorate_door(door, i, s, wd)
        h = self.height
        mjcf.box(door, f"{self.name}_door{i}_window", (-self.door_thickness - 0.001, s * (wd / 2 - 0.01), h / 2),
                 (0.001, wd / 2 - 0.05, h / 2 - 0.05), (0.05, 0.06, 0.07, 1), collide=False)

    def bind(self, sim):
        super().bind(sim)
        self._button_adr = self._qpos_adr(sim, f"{self.name}_button_joint")
        self._button_dof = int(sim.model.get_joint_qvel_addr(f"{self.name}_button_joint"))

    def button_depth(self, sim) -> float:
        return float(sim.data.qpos[self._button_adr])

    def button_pressed(self, sim) -> bool:
        return self.button_depth(sim) > self.press_threshold

    def set_button_depth(self, sim, depth: float) -> None:
        sim.data.qpos[self._button_adr] = depth
        sim.data.qvel[self._button_dof] = 0.0

    def button_pos(self, sim) -> np.ndarray:
        return np.array(sim.data.get_body_xpos(f"{self.name}_button"))

    @property
    def button_half_length(self) -> float:
        """Half-length of the button cap along the press direction (it stands out of the panel face)."""
        return 0.006 + self.button_reach / 2

    def button_front(self, sim) -> np.ndarray:
        """World centre of the button cap's front face, and the direction a press pushes it (box +x)."""
        push = np.array(sim.data.get_body_xmat(f"{self.name}_button")).reshape(3, 3)[:, 0]
        return self.button_pos(sim) - self.button_half_length * push, push

    def latched(self, sim) -> bool:
        """The latch holds the door shut (the door spring's reference is the closed angle)."""
        return float(sim.model._model.qpos_spring[self._door_adrs[0]]) == 0.0

    def _set_latch(self, sim, latched: bool) -> None:
        sim.model._model.qpos_spring[self._door_adrs[0]] = 0.0 if latched else self.open_angle

    def set_open(self, sim, angle: float | None = None) -> None:
        """Reset helper: the door at ``angle`` (default: where its spring rests), unlatched."""
        self.set_door_angle(sim, 0, self.open_angle if angle is None else angle)
        self._set_latch(sim, False)
        self._swung = True
        self.set_button_depth(sim, 0.0)

    def set_closed(self, sim) -> None:
        self.set_door_angle(sim, 0, 0.0)
        self._set_latch(sim, True)
        self._swung = False
        self.set_button_depth(sim, 0.0)

    def update(self, sim) -> None:
        """Once per control step: a press releases the latch; a door that swung open and is pushed back latches."""
        if self.latched(sim):
            if self.button_pressed(sim):
                self._set_latch(sim, False)
                self._swung = False
            return
        angle = self.door_angle(sim)
        if angle > self.open_threshold:
            self._swung = True
        if self._swung and angle < self.latch_angle and not self.button_pressed(sim):
            self._set_latch(sim, True)

    def state(self, sim):
        return {**super().state(sim), f"{self.name}_button_pressed": self.button_pressed(sim),
                f"{self.name}_latched": self.latched(sim)}


@dataclass
class Cabinet(_DoorBox):
    """A cabinet on the counter with one door (hinged on its -y edge) or two (hinged on their outer edges)
    and a shelf inside. Doors have no spring or latch: they stay where they are left."""

    doors: int = 1
    shelf_z: float = 0.10  # shelf top above the cabinet's base
    height: float = 0.42

    def door_spans(self):
        w = self.width
        if self.doors == 1:
            return [(-w / 2, w)]
        if self.doors == 2:
            return [(-w / 2, w / 2), (w / 2, -w / 2)]
        raise ValueError(f"a Cabinet has 1 or 2 doors, got {self.doors}")

    @property
    def shelf_top(self) -> float:
        return self.top_z + self.shelf_z

    def build_inside(self, root):
        d, w, t = self.depth, self.width, self.wall
        mjcf.box(root, f"{self.name}_shelf", (t / 2, 0, self.shelf_z - t / 2), (d / 2 - t / 2, w / 2 - t, t / 2),
                 self.inner_rgba, friction="1 0.005 0.0001")

    def on_shelf(self, pos) -> bool:
        """Inside, above the shelf."""
        return self.contains(pos, z_floor=self.shelf_top)
