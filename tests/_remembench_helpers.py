"""Shared fixtures for the remembench tests: one env per (task, options), built once per session."""

from __future__ import annotations

import functools

import remembench


@functools.lru_cache(maxsize=None)
def cached_env(task: str, variant: str = "lite", render: bool = False, camera_size: int = 64):
    return remembench.make(task, variant, render=render, camera_size=camera_size)


LITE_TASKS = remembench.available_tasks()
