"""Scripted experts: they solve each lite task, and the memoryless expert differs only by guessing."""

from __future__ import annotations

import numpy as np
import pytest

import remembench
from _remembench_helpers import LITE_TASKS, cached_env
from remembench.rollout import run_expert_episode
from remembench.tasks.base import CONTROL_FREQ


# milestones that mark a wrong choice or a spoilt episode; every other milestone is a stage a success passes
FAILURE_MILESTONES = {"reopened_wrong", "put_on_wrong_saucer", "put_down_elsewhere", "put_down_wrong_spot",
                      "wrong_burner_on", "off_early", "off_late", "add_early", "add_late", "off_before_adding",
                      "door_shut_too_early", "overreached", "plate_moved"}


@pytest.mark.parametrize("task", LITE_TASKS)
def test_expert_solves_lite_task_on_a_few_seeds(task):
    env = cached_env(task)
    for seed in (0, 1, 2):
        flags = []  # (memory_needed, success) per step: the evaluator's "reached decision" reads the first
        infos = []
        res = run_expert_episode(env, seed=seed, on_step=lambda e, o, i: (flags.append((i["memory_needed"], i["success"])),
                                                                          infos.append(i)))
        assert res.success, f"{task} seed {seed}: expert failed after {res.steps} steps"
        assert res.steps < env.unwrapped.horizon
        first_needed = next((k for k, (m, _) in enumerate(flags) if m), None)
        first_success = next(k for k, (_, s) in enumerate(flags) if s)
        assert first_needed is not None and first_needed < first_success, f"{task}: memory_needed never came first"
        # a success passes every stage milestone and no failure one; the milestones latch, starting all false
        reached = infos[-1]["milestones"]
        assert reached
        assert {k for k, v in reached.items() if v} == set(reached) - FAILURE_MILESTONES, (task, seed, reached)
        assert not any(i["memory_error"] for i in infos)
        for before, after in zip(infos, infos[1:]):
            assert all(after["milestones"][k] for k, v in before["milestones"].items() if v)


def test_milestones_are_false_at_reset():
    for task in LITE_TASKS:
        env = cached_env(task)
        _, info = env.reset(seed=5)
        assert info["milestones"] and not any(info["milestones"].values()), (task, info["milestones"])
        # the memory-error flags are some of the task's failure milestones, and none is reached yet
        flags = [f for group in env.unwrapped.sim_env.MEMORY_ERRORS for f in group]
        assert flags and set(flags) <= set(info["milestones"]) & FAILURE_MILESTONES, (task, flags)
        assert info["memory_error"] is False


@pytest.mark.parametrize("task", ["CookMeat", "WashAndReturnToContainer"])
def test_expert_with_action_noise_still_succeeds(task):
    env = cached_env(task)
    assert run_expert_episode(env, seed=4, noise=0.05).success


def test_expert_memory_field_holds_the_cue():
    env = cached_env("WashAndReturnToContainer")
    obs, info = env.reset(seed=11, options={"memory_class": 1})
    expert = remembench.make_expert(env)
    expert.reset(obs, info)
    obs, *_ = env.step(expert.act(obs, info))
    assert expert.memory == 1  # which saucer, remembered during the cue window


def test_memoryless_expert_fails_when_its_guess_is_wrong():
    # the same episode, memoryless: whenever its guess differs from the truth, the episode fails
    env = cached_env("WashAndReturnToContainer")
    outcomes = []
    for seed in range(4):
        obs, info = env.reset(seed=seed)
        expert = remembench.make_expert(env, memoryless=True, seed=seed)
        expert.reset(obs, info)
        for _ in range(env.unwrapped.horizon):
            obs, _, term, trunc, info = env.step(expert.act(obs, info))
            if term or trunc:
                break
        assert expert.guessed
        outcomes.append((expert.memory == info["params"]["saucer"], info["success"], info["milestones"],
                         info["memory_error"]))
    for right_guess, success, reached, memory_error in outcomes:
        assert right_guess == success and memory_error == (not right_guess)
        assert reached["put_on_right_saucer"] == right_guess and reached["put_on_wrong_saucer"] == (not right_guess)
    assert {g for g, *_ in outcomes} == {True, False}  # the seeds cover both a right and a wrong guess


def test_make_expert_rejects_foreign_envs():
    import gymnasium as gym

    with pytest.raises(ValueError, match="ReMemBench"):
        remembench.make_expert(gym.make("CartPole-v1"))


def test_expert_actions_have_the_env_action_shape():
    env = cached_env("CookMeat")
    obs, info = env.reset(seed=0)
    expert = remembench.make_expert(env)
    expert.reset(obs, info)
    a = expert.act(obs, info)
    assert a.shape == (11,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)


def test_full_variant_starts_away_and_lite_starts_parked():
    lite, full = cached_env("CookMeat"), cached_env("CookMeat", "full")
    _, info = lite.reset(seed=3)
    assert info["params"]["base_start"] == [0.0, 0.0]
    assert np.allclose(lite.unwrapped.sim_env.base_offset(), 0.0)
    _, info = full.reset(seed=3)
    x, y = info["params"]["base_start"]
    se = full.unwrapped.sim_env
    assert se.FULL_START_X[0] <= x <= se.FULL_START_X[1] and se.FULL_START_Y[0] <= abs(y) <= se.FULL_START_Y[1]
    assert np.allclose(se.base_offset(), [x, y])
    _, again = full.reset(seed=3)
    assert again["params"]["base_start"] == [x, y]  # seeded like everything else in the episode


def test_drive_brings_the_base_to_its_work_pose_with_the_arm_along():
    env = cached_env("CookMeat", "full")
    obs, info = env.reset(seed=0)
    expert = remembench.make_expert(env, seed=0)
    expert.reset(obs, info)
    se = env.unwrapped.sim_env
    arm_in_base = obs["robot0_base_to_eef_pos"].copy()
    for step in range(120):
        obs, *_ = env.step(expert.act(obs, info))
        if np.abs(se.base_offset()).max() < 0.01:
            break
    assert np.abs(se.base_offset()).max() < 0.01, f"base still at {se.base_offset()} after {step + 1} steps"
    assert np.abs(obs["robot0_base_to_eef_pos"] - arm_in_base).max() < 0.03  # the arm rode along, held in the base frame


@pytest.mark.slow
@pytest.mark.parametrize("task", LITE_TASKS)
def test_expert_solves_full_task(task):
    env = cached_env(task, "full")
    for seed in (0, 1):
        res = run_expert_episode(env, seed=seed)
        assert res.success, f"{task}-full seed {seed}: expert failed after {res.steps} steps"


def test_expert_drives_in_and_solves_a_full_task():
    """The default suite's full-variant run (all eight are in the slow test above)."""
    env = cached_env("WashAndReturnToContainer", "full")
    res = run_expert_episode(env, seed=1)
    assert res.success and res.steps < env.unwrapped.horizon


def test_expert_opens_the_latched_microwave_with_its_button():
    """MicrowaveBreadsticks-full starts with the door latched: the expert drives in front of the panel and
    presses the button; the press (read from the button's joint) releases the latch and the door swings open."""
    env = cached_env("MicrowaveBreadsticks", "full")
    obs, info = env.reset(seed=2)
    assert obs["instruction"].startswith("Open the microwave")
    se = env.unwrapped.sim_env
    mw = se.container
    assert mw.latched(se.sim) and mw.door_angle(se.sim, 0) < 0.05
    expert = remembench.make_expert(env, seed=2)
    expert.reset(obs, info)
    pressed_at = None
    for step in range(260):
        obs, _, _, _, info = env.step(expert.act(obs, info))
        if pressed_at is None and mw.button_pressed(se.sim):
            pressed_at = step
        if mw.door_angle(se.sim, 0) > 1.45 and np.abs(se.base_offset()).max() < 0.02:
            break
    assert pressed_at is not None, "the button never went in"
    assert not mw.latched(se.sim) and mw.door_angle(se.sim, 0) > 1.45, "the door did not swing open"
    assert np.abs(se.base_offset()).max() < 0.02  # and the base is back at its work pose


def test_vegetable_decision_steps_start_after_the_arm_has_settled():
    """CookMeatAndVegetable-full's first timer is probed while the vegetable is held over the pan: its decision
    steps start once the arm has stopped moving, so the hold's settling transient cannot date them."""
    env = cached_env("CookMeatAndVegetable", "full")
    se = env.unwrapped.sim_env
    joint_vel = se.robots[0]._ref_joint_vel_indexes
    seen = []

    def on_decision(e, obs, info):
        context, _ = info["memory_class"]
        if context == 0:
            seen.append((se._phase()[1], float(np.abs(se.sim.data.qvel[joint_vel]).max())))

    res = run_expert_episode(env, seed=4, memory_class=0, on_decision=on_decision)
    assert res.success and seen
    assert seen[0][0] >= se.ADD_DECISION_AFTER_S["full"] * CONTROL_FREQ
    assert max(v for _, v in seen) < 2e-3, seen[:5]
