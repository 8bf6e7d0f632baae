"""Run one expert episode; the loop shared by certificates, rendering and tests."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable


@dataclass
class EpisodeResult:
    success: bool
    steps: int
    seconds: float
    memory_class: int
    frames: list = field(default_factory=list)


def run_expert_episode(env, seed: int, memoryless: bool = False, noise: float = 0.0, memory_class: int | None = None,
                       on_step: Callable | None = None, on_decision: Callable | None = None,
                       record: bool = False) -> EpisodeResult:
    """Reset ``env`` with ``seed`` and let the (memoryless) expert act until success or the horizon.

    ``on_step(env, obs, info)`` is called after every step; ``on_decision(env, obs, info)`` on every
    decision step whose observation the expert acts on before it has committed to its memory (the
    observations a policy must decide from); ``record`` keeps the camera frames.
    """
    from remembench.experts import make_expert

    t0 = time.perf_counter()
    options = None if memory_class is None else {"memory_class": int(memory_class)}
    obs, info = env.reset(seed=seed, options=options)
    expert = make_expert(env, noise=noise, memoryless=memoryless, seed=seed)
    expert.reset(obs, info)
    frames = []
    base = env.unwrapped
    if record:
        frames.append(base.render_cameras())
    steps = 0
    for steps in range(1, base.horizon + 1):
        if on_decision is not None and info["decision_step"] and not expert.committed:
            on_decision(env, obs, info)
        obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
        if record:
            frames.append(base.render_cameras())
        if on_step is not None:
            on_step(env, obs, info)
        if terminated or truncated:
            break
    return EpisodeResult(bool(info["success"]), steps, time.perf_counter() - t0,
                         int(base.sim_env.spec.memory_class), frames)
