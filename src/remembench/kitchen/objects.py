"""Movable objects: robosuite's primitives for fruit, meat, vegetables and breadsticks; its mesh objects where named."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from robosuite.models.objects import BoxObject, CapsuleObject, CompositeObject, CylinderObject

# name -> (shape, half size, rgba). Fruit are boxes/capsules with rounded looks rather than spheres:
# spheres roll away when nudged (see ROBOSUITE-NOTES).
FRUIT = {
    "apple": ("box", (0.024, 0.024, 0.024), (0.80, 0.10, 0.10, 1)),
    "lemon": ("box", (0.027, 0.02, 0.02), (0.95, 0.85, 0.15, 1)),
    "lime": ("box", (0.022, 0.022, 0.022), (0.35, 0.75, 0.20, 1)),
    "orange": ("cylinder", (0.025, 0.022), (0.98, 0.55, 0.10, 1)),
}
MEAT = {
    "steak": ("box", (0.045, 0.03, 0.012), (0.62, 0.18, 0.15, 1)),
    "chicken": ("box", (0.04, 0.028, 0.014), (0.93, 0.75, 0.60, 1)),
}
VEGETABLES = {
    "carrot": ("box", (0.035, 0.014, 0.014), (0.95, 0.45, 0.08, 1)),  # a box: a held capsule slowly rolls
    "broccoli": ("box", (0.022, 0.022, 0.022), (0.15, 0.55, 0.15, 1)),
}
BREAD = {
    "breadstick": ("box", (0.05, 0.016, 0.015), (0.85, 0.65, 0.35, 1)),
    "baguette": ("box", (0.05, 0.018, 0.016), (0.75, 0.50, 0.25, 1)),
}
BOTTLES = {  # "bottle": a cylinder lying on its side (axis along x), so it fits a drawer and a top-down grasp
    "olive oil": ("bottle", (0.021, 0.045), (0.45, 0.55, 0.10, 1)),
    "vinegar": ("bottle", (0.021, 0.045), (0.55, 0.15, 0.20, 1)),
    "soy sauce": ("bottle", (0.021, 0.045), (0.20, 0.12, 0.08, 1)),
}
# tableware: (radius, half height); a solid body with a darker (bowl) or lighter (plate) inner disc on top,
# which is what the cameras see from above. Bowls fit between the open fingers (6 cm across).
BOWLS = {
    "white bowl": ("bowl", (0.030, 0.022), (0.93, 0.93, 0.90, 1)),
    "blue bowl": ("bowl", (0.029, 0.024), (0.30, 0.45, 0.78, 1)),
    "wooden bowl": ("bowl", (0.031, 0.020), (0.60, 0.42, 0.25, 1)),
}
PLATES = {
    "white plate": ("plate", (0.045, 0.006), (0.95, 0.95, 0.93, 1)),
    "green plate": ("plate", (0.045, 0.006), (0.45, 0.70, 0.50, 1)),
}


@dataclass(frozen=True)
class ObjectKind:
    shape: str
    half_size: tuple
    rgba: tuple

    @property
    def half_height(self) -> float:
        if self.shape == "box":
            return self.half_size[2]
        if self.shape in ("capsule", "bottle"):  # lying on their side after lying_quat
            return self.half_size[0]
        return self.half_size[1]  # cylinder, bowl, plate


def kind(table: dict, name: str) -> ObjectKind:
    if name not in table:
        raise ValueError(f"unknown object {name!r}; choose one of {sorted(table)}")
    return ObjectKind(*table[name])


def make_object(name: str, k: ObjectKind, density: float = 600.0):
    """A free-jointed primitive object; friction with rolling resistance so nothing rolls away."""
    common = dict(name=name, rgba=list(k.rgba), density=density, friction=[1.5, 0.01, 0.001],
                  solref=[0.01, 1.0], obj_type="all", duplicate_collision_geoms=True)
    if k.shape == "box":
        return BoxObject(size=list(k.half_size), **common)
    if k.shape == "capsule":
        return CapsuleObject(size=list(k.half_size), **common)
    if k.shape in ("cylinder", "bottle"):
        return CylinderObject(size=list(k.half_size), **common)
    if k.shape in ("bowl", "plate"):
        return _tableware(name, k, density)
    raise ValueError(f"unknown shape {k.shape!r}")


def lying_quat(shape: str) -> np.ndarray:
    """Capsules and cylinders lie on their side (axis along y) so a top-down grasp closes on them."""
    if shape == "capsule":
        return np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])  # wxyz, 90 deg about x
    if shape == "bottle":
        return np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])  # 90 deg about y: axis along x
    return np.array([1.0, 0, 0, 0])


def _tableware(name: str, k: ObjectKind, density: float):
    """A bowl or plate: one colliding cylinder, with a visual disc on top (the bowl's shaded inside, a plate's well)."""
    r, hh = k.half_size
    shade = 0.55 if k.shape == "bowl" else 1.06
    inner = tuple(min(1.0, c * shade) for c in k.rgba[:3]) + (1.0,)
    return CompositeObject(
        name=name, total_size=[r, r, hh], geom_types=["cylinder", "cylinder"],
        geom_sizes=[[r, hh], [r * (0.78 if k.shape == "bowl" else 0.7), 0.0008]],
        geom_locations=[[0, 0, 0], [0, 0, hh]], geom_names=["body", "inner"],
        geom_rgbas=[list(k.rgba), list(inner)], geom_frictions=[[1.5, 0.01, 0.001], [1.5, 0.01, 0.001]],
        density=density, solref=(0.01, 1.0), locations_relative_to_center=True, obj_types=["all", "visual"])
