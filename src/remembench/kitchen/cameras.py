"""The two policy cameras, with RoboCasa's names: a base-mounted agent view and the eye-in-hand view."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from remembench.kitchen.mjcf import fmt

AGENTVIEW = "robot0_agentview_center"
EYE_IN_HAND = "robot0_eye_in_hand"
CAMERAS = (AGENTVIEW, EYE_IN_HAND)
IMAGE_KEYS = tuple(f"{c}_image" for c in CAMERAS)


def look_at_xyaxes(eye, target) -> str:
    """MuJoCo ``xyaxes`` for a camera at ``eye`` looking at ``target`` with world z up in the image."""
    fwd = np.asarray(target, float) - np.asarray(eye, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return fmt(np.concatenate([right, up]))


def add_agentview_camera(worldbody: ET.Element, base_body: str = "mobilebase0_base",
                         eye=(0.05, 0.0, 1.95), target=(0.64, 0.0, 0.90), fovy: float = 38.0) -> None:
    """Mount the agent-view camera on the mobile base (it moves with the base, as in RoboCasa)."""
    for body in worldbody.iter("body"):
        if body.get("name") == base_body:
            ET.SubElement(body, "camera", name=AGENTVIEW, mode="fixed", pos=fmt(eye),
                          xyaxes=look_at_xyaxes(eye, target), fovy=f"{fovy:.3g}")
            return
    raise ValueError(f"cannot mount {AGENTVIEW}: body {base_body!r} not in the model")


def project_points(sim, camera: str, points, aspect: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> normalised pixel coordinates (N, 2) in ``camera``'s image (u right, v down,
    both in [0, 1] inside the picture) and a visibility mask (N,): in front of the camera and inside the
    frame. Occlusion is not checked (a drawer's contents count as visible). ``aspect``: width / height."""
    cam = sim.model.camera_name2id(camera)
    pos = np.asarray(sim.data.cam_xpos[cam], float)
    rot = np.asarray(sim.data.cam_xmat[cam], float).reshape(3, 3)  # columns: camera x (right), y (up), z (back)
    p = (np.asarray(points, float).reshape(-1, 3) - pos) @ rot
    depth = -p[:, 2]
    half = np.tan(np.deg2rad(float(sim.model.cam_fovy[cam])) / 2)
    ahead = np.where(depth > 0, depth, np.nan)  # points behind the camera give NaN, then count as not visible
    with np.errstate(invalid="ignore"):
        u = 0.5 + p[:, 0] / ahead / (2 * half * aspect)
        v = 0.5 - p[:, 1] / ahead / (2 * half)
    uv = np.stack([u, v], axis=1)
    visible = (depth > 0) & np.all((uv >= 0) & (uv <= 1), axis=1)
    return np.where(visible[:, None], uv, 0.0).astype(np.float32), visible
