"""Shared fixtures for the encoder / feature-cache / sampler tests: tiny HDF5 files in our layout.

Values encode where they come from, so windows can be checked against hand-computed indices:
``actions[t] = [1000*d + t, d, t % 7]``, ``robot0_eef_pos[t] = [t, t + 0.5, d]``,
``robot0_gripper_qpos[t] = [-t, 100 + d]`` and every frame of camera c at step t is a constant
image of value ``frame_value(d, t, c)``.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

CAMERAS = ("robot0_agentview_center", "robot0_eye_in_hand")


def frame_value(d: int, t: int, c: int) -> int:
    return (7 * d + t + 50 * c) % 250


def decode_frame_value(feature: np.ndarray) -> np.ndarray:
    """Inverse of the patch16 encoding of a constant image: value/255 - 0.5."""
    return np.round((np.asarray(feature, np.float64) + 0.5) * 255).astype(int)


def write_demo_file(path: str | Path, lengths=(10, 7), image_size: int = 16, cameras=CAMERAS,
                    instructions=None, textured: bool = False, seed: int = 0) -> Path:
    path = Path(path)
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Test", "type": 1, "env_kwargs": {}})
        data.attrs["total"] = int(sum(lengths))
        for d, n in enumerate(lengths):
            g = data.create_group(f"demo_{d}")
            g.attrs["num_samples"] = n
            g.attrs["model_file"] = "<mujoco/>"
            text = instructions[d] if instructions else f"task {d % 2}"
            g.attrs["ep_meta"] = json.dumps({"lang": text})
            t = np.arange(n, dtype=np.float32)
            g.create_dataset("actions", data=np.stack([1000 * d + t, np.full(n, d, np.float32), t % 7], 1))
            g.create_dataset("states", data=np.zeros((n, 3)))
            obs = g.create_group("obs")
            obs.create_dataset("robot0_eef_pos", data=np.stack([t, t + 0.5, np.full(n, d, np.float32)], 1))
            obs.create_dataset("robot0_gripper_qpos", data=np.stack([-t, np.full(n, 100 + d, np.float32)], 1))
            for c, cam in enumerate(cameras):
                img = np.zeros((n, image_size, image_size, 3), np.uint8)
                for step in range(n):
                    img[step] = frame_value(d, step, c)
                if textured:
                    img = np.clip(img.astype(int) + rng.integers(0, 40, img.shape), 0, 255).astype(np.uint8)
                obs.create_dataset(f"{cam}_image", data=img)
    return path


def bump_action(path: str | Path, demo: str = "demo_0", value: float = -1.0) -> None:
    """Change one action in place (changes the dataset's content hash)."""
    with h5py.File(path, "r+") as f:
        f[f"data/{demo}/actions"][0, 0] = value


def write_training_demos(path: str | Path, lengths=(14, 11, 9), image_size: int = 8, task: str | None = None,
                         gripper_dims: int = 2, action_offset: float = 0.0, seed: int = 0,
                         instructions: tuple[str, ...] | None = None) -> Path:
    """A robomimic-layout file for training runs: 2 cameras, 2 proprio keys, actions that follow the
    proprio. With ``task``, env_args name it and the camera size (as a ReMemBench collection does) and
    every demo's instruction is "do <task>"; without, instructions alternate "put item 0/1 away";
    ``instructions`` cycles through the given ones instead."""
    path = Path(path)
    rng = np.random.default_rng(seed)
    kwargs = {"task": task, "camera_size": image_size} if task else {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": task or "Tiny", "type": 1, "env_kwargs": kwargs})
        data.attrs["total"] = int(sum(lengths))
        for d, n in enumerate(lengths):
            g = data.create_group(f"demo_{d}")
            g.attrs["num_samples"] = n
            g.attrs["model_file"] = "<mujoco/>"
            lang = (instructions[d % len(instructions)] if instructions else
                    f"do {task}" if task else f"put item {d % 2} away")
            g.attrs["ep_meta"] = json.dumps({"lang": lang})
            pos = rng.normal(size=(n, 3)).astype(np.float32)
            actions = np.concatenate([pos[:, :2], np.full((n, 1), d, np.float32)], 1) + action_offset
            g.create_dataset("actions", data=actions)
            g.create_dataset("states", data=np.zeros((n, 4)))
            obs = g.create_group("obs")
            obs.create_dataset("robot0_eef_pos", data=pos)
            obs.create_dataset("robot0_gripper_qpos", data=rng.normal(size=(n, gripper_dims)).astype(np.float32))
            for cam in CAMERAS:
                obs.create_dataset(f"{cam}_image", data=rng.integers(0, 255, (n, image_size, image_size, 3),
                                                                     dtype=np.uint8))
    return path
