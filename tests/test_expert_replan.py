"""Experts that re-plan from the scene (``Expert.replan``): they finish episodes someone else began."""

from __future__ import annotations

import numpy as np
import pytest

import remembench
from remembench.experts import make_expert

REPLANNING = ["RetrieveFruit", "RetrieveOil", "MicrowaveBreadsticks", "RelocateBowls"]
SEED = 1000


def run_with_prefix(task: str, prefix: str, k: int, extra: int):
    """``prefix`` acts for the first ``k`` steps ("idle": zero actions, "own": the expert's own plan
    run in a second expert), then the expert replans and finishes; horizon raised by ``extra``.
    Returns (success, steps, final info)."""
    env = remembench.make(task, "lite", render=False)
    horizon = env.unwrapped.horizon + extra
    env.close()
    env = remembench.make(task, "lite", render=False, horizon=horizon)
    try:
        obs, info = env.reset(seed=SEED)
        expert = make_expert(env, seed=SEED)
        expert.reset(obs, info)
        driver = None
        if prefix == "own":
            driver = make_expert(env, seed=SEED)
            driver.reset(obs, info)
        for t in range(horizon):
            if t < k:
                action = driver.act(obs, info) if driver else np.zeros(env.action_space.shape, np.float32)
            else:
                if t == k:
                    expert.replan(obs, info)
                action = expert.act(obs, info)
            obs, _, terminated, truncated, info = env.step(action)
            if info["success"] or terminated or truncated:
                return bool(info["success"]), t + 1, info
        return False, horizon, info
    finally:
        env.close()


@pytest.mark.parametrize("task", REPLANNING)
def test_expert_takes_over_after_an_idle_start(task):
    """Nothing was done for 120 steps: the plan that ran beside would be far ahead of the scene; the
    re-planned expert does every stage itself and succeeds (given the steps it needs)."""
    success, steps, info = run_with_prefix(task, "idle", 120, extra=120)
    assert success, f"{task}: the re-planned expert failed after an idle start ({steps} steps, {info['milestones']})"
    assert steps > 120


@pytest.mark.parametrize("task", ["RetrieveFruit", "MicrowaveBreadsticks"])
def test_expert_takes_over_mid_task_without_redoing_finished_stages(task):
    """Handed over half-way through its own plan, the re-planned expert succeeds within a few dozen
    steps of the uninterrupted expert (what was already done is not done again)."""
    env = remembench.make(task, "lite", render=False)
    try:
        from remembench.rollout import run_expert_episode

        plain = run_expert_episode(env, seed=SEED)
    finally:
        env.close()
    assert plain.success
    success, steps, info = run_with_prefix(task, "own", plain.steps // 2, extra=0)
    assert success, f"{task}: failed after a mid-task handover ({steps} steps, {info['milestones']})"
    assert steps <= plain.steps + 60, (steps, plain.steps)


def test_experts_without_a_scene_plan_say_so():
    env = remembench.make("CookMeat", "lite", render=False)
    try:
        obs, info = env.reset(seed=0)
        expert = make_expert(env, seed=0)
        expert.reset(obs, info)
        assert not expert.REPLANS
        with pytest.raises(NotImplementedError, match="cannot re-plan from the scene"):
            expert.replan(obs, info)
    finally:
        env.close()
