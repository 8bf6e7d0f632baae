"""Fast two-camera rendering for policies on a CPU.

The robot's visual meshes (~250k faces for PandaOmron) dominate the cost, so the model is
edited before compilation: robot visual meshes move to a hidden geom group and the low-poly
collision geoms are drawn instead. Shadows, reflections, skybox and multisampling are off.
"""

from __future__ import annotations

import atexit
import os
import weakref
import xml.etree.ElementTree as ET

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

ROBOT_PREFIXES = ("robot0_", "gripper0_", "mobilebase0_")
VISIBLE_GROUPS = (1, 2)  # fixtures/objects render from group 1, the robot's stand-in geoms from group 2
HIDDEN_GROUP = 3
ROBOT_RGBA = {"robot0_": "0.92 0.92 0.92 1", "gripper0_": "0.25 0.25 0.28 1", "mobilebase0_": "0.30 0.30 0.32 1"}


def lowpoly_robot_xml(xml: str) -> str:
    """Swap the robot's visual meshes for its collision geoms and turn off multisampling."""
    root = ET.fromstring(xml)
    body_prefix = {}
    for body in root.iter("body"):
        name = body.get("name", "")
        for p in ROBOT_PREFIXES:
            if name.startswith(p):
                for g in body.findall("geom"):
                    body_prefix[id(g)] = p
    for body in root.iter("body"):
        for g in list(body.findall("geom")):
            p = body_prefix.get(id(g))
            if p is None:
                continue
            if g.get("group", "0") == "1":
                g.set("group", str(HIDDEN_GROUP))
            elif g.get("group", "0") == "0":
                # a non-colliding, massless (outside inertiagrouprange) copy to draw; physics is untouched
                copy = ET.SubElement(body, "geom", dict(g.attrib))
                if copy.get("name"):
                    copy.set("name", copy.get("name") + "_lowpoly")
                copy.set("group", "2")
                copy.set("contype", "0")
                copy.set("conaffinity", "0")
                copy.set("rgba", ROBOT_RGBA[p])
                copy.attrib.pop("material", None)
    visual = root.find("visual")
    if visual is None:
        visual = ET.SubElement(root, "visual")
    quality = visual.find("quality")
    if quality is None:
        quality = ET.SubElement(visual, "quality")
    quality.set("offsamples", "0")
    quality.set("shadowsize", "0")
    return ET.tostring(root, encoding="unicode")


_LIVE = weakref.WeakSet()
_HOOKED = False


def _close_all() -> None:
    # EGL contexts freed by the garbage collector at interpreter exit print errors; close them first
    for r in list(_LIVE):
        r.close()


class CameraRenderer:
    """Renders named cameras of one MuJoCo model into uint8 (H, W, 3) arrays."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        self.model = model
        global _HOOKED
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        if not _HOOKED:  # registered after mujoco's EGL module, so it runs before EGL shuts down
            atexit.register(_close_all)
            _HOOKED = True
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 0
        for g in VISIBLE_GROUPS:
            self.option.geomgroup[g] = 1
        self.option.sitegroup[:] = 0
        _LIVE.add(self)

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        self.renderer.update_scene(data, camera=camera, scene_option=self.option)
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        flags[mujoco.mjtRndFlag.mjRND_FOG] = 0
        return self.renderer.render().copy()

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
