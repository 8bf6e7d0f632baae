"""Shared fixtures for the remembench tests: one env per (task, options), built once per session."""

from __future__ import annotations

import remembench


_ENVS: dict[tuple, object] = {}


def cached_env(task: str, variant: str = "lite", render: bool = False, camera_size: int = 64):
    key = (task, variant, render, camera_size)
    if key not in _ENVS:
        _ENVS[key] = remembench.make(task, variant, render=render, camera_size=camera_size)
    return _ENVS[key]


LITE_TASKS = remembench.available_tasks()


def close_cached_envs() -> None:
    """Close and forget every cached env (each holds a MuJoCo model and a GL context): keeps the
    test process small enough that later tests can still fork DataLoader workers."""
    import gc

    for env in _ENVS.values():
        env.close()
    _ENVS.clear()
    gc.collect()
