"""Tiny MJCF element builders so fixture code reads like a parts list."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np


def fmt(values) -> str:
    return " ".join(f"{float(v):.5g}" for v in np.ravel(values))


def body(parent: ET.Element, name: str, pos=(0, 0, 0), quat=None) -> ET.Element:
    el = ET.SubElement(parent, "body", name=name, pos=fmt(pos))
    if quat is not None:
        el.set("quat", fmt(quat))
    return el


def box(parent: ET.Element, name: str, pos, half_size, rgba, collide: bool = True, **extra) -> ET.Element:
    return geom(parent, name, "box", pos, half_size, rgba, collide, **extra)


def geom(parent: ET.Element, name: str, kind: str, pos, size, rgba, collide: bool = True, **extra) -> ET.Element:
    # Fixture geoms both collide and render (group 1, robosuite's visual group); the fast renderer
    # only draws groups 1-2, so these show up while the robot's hidden meshes do not.
    attrs = dict(name=name, type=kind, pos=fmt(pos), size=fmt(size), rgba=fmt(rgba), group="1")
    if not collide:
        attrs.update(contype="0", conaffinity="0")
    attrs.update({k: str(v) for k, v in extra.items()})
    return ET.SubElement(parent, "geom", attrs)


def inertial(parent: ET.Element, mass: float, half_size=(0.05, 0.05, 0.05), pos=(0, 0, 0)) -> ET.Element:
    # robosuite sets inertiagrouprange="0 0", so bodies built from group-1 geoms need an explicit inertial.
    hx, hy, hz = half_size
    diag = mass / 3.0 * np.array([hy**2 + hz**2, hx**2 + hz**2, hx**2 + hy**2])
    return ET.SubElement(parent, "inertial", pos=fmt(pos), mass=f"{mass:.5g}", diaginertia=fmt(diag))


def joint(parent: ET.Element, name: str, kind: str, axis, range_, damping=1.0, frictionloss=0.0,
          pos=(0, 0, 0), **extra) -> ET.Element:
    attrs = dict(name=name, type=kind, axis=fmt(axis), range=fmt(range_), limited="true",
                 damping=f"{damping:.5g}", frictionloss=f"{frictionloss:.5g}", pos=fmt(pos))
    attrs.update({k: str(v) for k, v in extra.items()})
    return ET.SubElement(parent, "joint", attrs)


def site(parent: ET.Element, name: str, pos, size=0.005, rgba=(0, 0, 0, 0)) -> ET.Element:
    return ET.SubElement(parent, "site", name=name, pos=fmt(pos), size=fmt([size]), rgba=fmt(rgba), group="3")
