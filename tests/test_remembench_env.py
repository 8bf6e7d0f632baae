"""ReMemBench environments: registry, options, observations, determinism, bad input, fixture state readers."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import remembench
from _remembench_helpers import LITE_TASKS, cached_env


def test_available_tasks_are_registered_with_gymnasium():
    assert "CookMeat" in LITE_TASKS and "WashAndReturnToContainer" in LITE_TASKS
    for task in LITE_TASKS:
        for variant in remembench.VARIANTS:
            assert f"remembench/{task}-{variant}-v0" in gym.registry


def test_unknown_task_lists_available_ones():
    with pytest.raises(ValueError, match="available tasks: .*CookMeat"):
        remembench.make("CookSoup")
    with pytest.raises(ValueError, match="CookMeat"):
        remembench.make("remembench/CookSoup-lite-v0")


@pytest.mark.parametrize("options, key", [({"camera_size": 0}, "camera_size"), ({"camera_size": "big"}, "camera_size"),
                                          ({"render": "yes"}, "render"), ({"horizon": -3}, "horizon"),
                                          ({"colour": 1}, "colour")])
def test_invalid_options_fail_at_make_time(options, key):
    with pytest.raises(ValueError, match=key):
        remembench.make("CookMeat", "lite", **options)


def test_unknown_variant_fails():
    with pytest.raises(ValueError, match="variant"):
        remembench.make("CookMeat", "medium")


def test_gym_make_and_observation_contract():
    env = gym.make("remembench/CookMeat-lite-v0", camera_size=64)
    obs, info = env.reset(seed=0)
    assert env.unwrapped.action_dim == 11 and env.action_space.shape == (11,)
    for key in remembench.IMAGE_KEYS:
        assert obs[key].shape == (64, 64, 3) and obs[key].dtype == np.uint8
        assert obs[key].std() > 5  # a real picture, not a blank frame
    for key in remembench.PROPRIO_KEYS:
        assert obs[key].dtype == np.float32
    assert isinstance(obs["instruction"], str) and "seconds" in obs["instruction"]
    assert obs in env.observation_space
    for field in ("success", "task", "variant", "memory_variable", "memory_value", "cue_window", "decision_step",
                  "privileged"):
        assert field in info
    assert info["task"] == "CookMeat" and info["variant"] == "lite"
    meta = env.unwrapped.ep_meta()
    assert meta["instruction"] == obs["instruction"] and meta["memory_variable"] == "elapsed_time_since_on"
    assert meta["num_choices"] == env.unwrapped.sim_env.num_choices and 0 <= meta["memory_class"] < meta["num_choices"]
    assert env.unwrapped.env_args()["env_name"] == "remembench/CookMeat-lite-v0"
    assert "<mujoco" in env.unwrapped.model_xml()[:200]
    env.close()


def _vm_data_mb() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmData:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmData in /proc/self/status")


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the process size from Linux's /proc")
def test_closing_an_env_frees_its_simulation_at_once():
    """Each env's MuJoCo arena is over a gigabyte of address space. close() must free it then, not at
    some later garbage collection: a process that builds envs one after another (evaluation, the
    tests) otherwise grows until it can no longer fork (ENOMEM under Linux's overcommit heuristic)."""
    import gc

    gc.collect()
    gc.disable()  # only close() may free the simulation here
    try:
        sizes = []
        for _ in range(3):
            env = remembench.make("RetrieveFruit", "lite", render=False)
            env.reset(seed=0)
            env.close()
            assert env.unwrapped.sim_env.sim is None
            del env
            sizes.append(_vm_data_mb())
    finally:
        gc.enable()
    # a leaked env would add its whole arena (~1400 MB) per round
    assert sizes[2] - sizes[0] < 300, f"address space grew {sizes} MB over closed envs"


def test_render_false_has_no_image_keys():
    env = cached_env("CookMeat")
    obs, _ = env.reset(seed=1)
    assert not any(k in obs for k in remembench.IMAGE_KEYS)
    assert obs in env.observation_space


@pytest.mark.parametrize("variant", ["lite", "full"])
@pytest.mark.parametrize("task", LITE_TASKS)
def test_reset_is_deterministic_per_seed(task, variant):
    env = cached_env(task, variant, render=True)
    obs_a, info_a = env.reset(seed=7)
    state_a = env.unwrapped.get_state()
    for _ in range(3):
        env.step(np.zeros(11, np.float32))
    obs_b, info_b = env.reset(seed=8)
    obs_c, info_c = env.reset(seed=7)
    assert obs_a["instruction"] == obs_c["instruction"] and info_a["params"] == info_c["params"]
    np.testing.assert_array_equal(state_a, env.unwrapped.get_state())
    for key in remembench.IMAGE_KEYS:
        np.testing.assert_array_equal(obs_a[key], obs_c[key])
    different = (info_a["params"] != info_b["params"]) or not np.array_equal(state_a, env.unwrapped.get_state())
    assert different or obs_a["instruction"] != obs_b["instruction"]


def test_same_seed_gives_same_frames_after_steps():
    env = cached_env("WashAndReturnToContainer", render=True)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.5, 0.5, (15, 11)).astype(np.float32)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=3)
        for a in actions:
            obs, *_ = env.step(a)
        runs.append(obs)
    for key in remembench.IMAGE_KEYS + remembench.PROPRIO_KEYS:
        np.testing.assert_array_equal(runs[0][key], runs[1][key])


@pytest.mark.parametrize("variant", ["lite", "full"])
@pytest.mark.parametrize("task", LITE_TASKS)
def test_gymnasium_env_checker_passes(task, variant):
    from gymnasium.utils.env_checker import check_env

    env = cached_env(task, variant, render=True)
    check_env(env, skip_render_check=True)


@pytest.mark.parametrize("bad, match", [(np.zeros(7), "shape"), (np.zeros((1, 11)), "shape"),
                                        (np.full(11, np.nan), "NaN"), (np.r_[np.zeros(10), np.inf], "NaN/inf")])
def test_bad_actions_are_rejected_and_env_stays_usable(bad, match):
    env = cached_env("CookMeat")
    env.reset(seed=0)
    before = env.unwrapped.get_state()
    with pytest.raises(ValueError, match=match):
        env.step(bad)
    np.testing.assert_array_equal(before, env.unwrapped.get_state())
    obs, r, term, trunc, info = env.step(np.zeros(11, np.float32))
    assert np.all(np.isfinite(obs["robot0_eef_pos"]))


def test_set_state_restores_the_scene():
    env = cached_env("CookMeat")
    env.reset(seed=2)
    for _ in range(5):
        env.step(np.r_[0.3, 0, -0.2, np.zeros(8)].astype(np.float32))
    s = env.unwrapped.get_state()
    env.unwrapped.sim_env.sim.forward()  # after mj_step, positions lag the integrated state by one step
    eef = env.unwrapped.sim_env.sim.data.get_site_xpos("gripper0_right_grip_site").copy()
    for _ in range(5):
        env.step(np.r_[-0.5, 0.5, 0.5, np.zeros(8)].astype(np.float32))
    env.unwrapped.set_state(s)
    np.testing.assert_allclose(env.unwrapped.sim_env.sim.data.get_site_xpos("gripper0_right_grip_site"), eef)
    with pytest.raises(ValueError, match="shape"):
        env.unwrapped.set_state(s[:-1])


def test_reset_memory_class_option_forces_the_memory_value():
    env = cached_env("WashAndReturnToContainer")
    for c in (0, 1):
        _, info = env.reset(seed=5, options={"memory_class": c})
        assert info["params"]["saucer"] == c and info["cue_window"]
    with pytest.raises(ValueError, match="memory_class"):
        env.reset(seed=5, options={"memory_class": 9})


# ----- fixture state readers agree with their joints -----

def test_stove_knob_state_follows_its_joint():
    env = cached_env("CookMeat")
    env.reset(seed=0)
    e = env.unwrapped.sim_env
    knob = e.stove.knobs[0]
    for angle, on in ((0.0, False), (0.1, False), (knob.on_threshold + 0.05, True), (knob.max_angle, True)):
        knob.set_angle(e.sim, angle)
        e.sim.forward()
        assert knob.is_on(e.sim) == on
        assert e.fixture_states()["burner0_on"] == on
        assert abs(e.sim.data.qpos[e.sim.model.get_joint_qpos_addr("stove_knob0_joint")] - angle) < 1e-12
        e.update_fixture_visuals()
        flame = e.sim.model.geom_rgba[e.sim.model.geom_name2id("stove_burner0_flame"), 3]
        assert (flame > 0) == on


def test_sink_water_follows_faucet_lever():
    env = cached_env("WashAndReturnToContainer")
    env.reset(seed=0)
    e = env.unwrapped.sim_env
    assert e.sink.water_on(e.sim)  # these tasks start with the water running
    e.sink.lever.set_angle(e.sim, 0.0)
    e.sim.forward()
    assert not e.fixture_states()["water_on"]


def test_knob_turns_on_when_pushed_and_stays():
    env = cached_env("CookMeat")
    env.reset(seed=0)
    e = env.unwrapped.sim_env
    knob = e.stove.knobs[e.spec.params["burner"]]
    assert not knob.is_on(e.sim)
    knob.set_angle(e.sim, knob.max_angle)
    e.sim.forward()
    for _ in range(20):  # no detent: a lever at its limit rests there
        env.step(np.zeros(11, np.float32))
    assert knob.is_on(e.sim)


def test_drawer_state_follows_its_slide_joint():
    env = cached_env("RetrieveFruit")
    _, info = env.reset(seed=0)
    e = env.unwrapped.sim_env
    assert all(info["privileged"]["fixtures"][f"drawer{i}_open"] for i in range(3))  # all open at the start
    for opening, is_open in ((0.0, False), (0.03, False), (0.1, True)):
        e.drawers.set_opening(e.sim, 1, opening)
        e.sim.forward()
        adr = e.sim.model.get_joint_qpos_addr("drawers_drawer1_joint")
        assert abs(e.sim.data.qpos[adr] + opening) < 1e-12  # the joint slides toward the robot (-x)
        assert e.fixture_states()["drawer1_open"] == is_open
        assert abs(e.drawers.opening(e.sim, 1) - opening) < 1e-12



def _hold_steps(env, n):
    for _ in range(n):
        env.step(np.zeros(11, np.float32))


def test_microwave_door_and_button_follow_their_joints():
    env = cached_env("MicrowaveBreadsticks")
    _, info = env.reset(seed=0)
    e = env.unwrapped.sim_env
    mw = e.container
    assert info["privileged"]["fixtures"]["microwave_door0_open"]  # the task starts with the door open
    adr = e.sim.model.get_joint_qpos_addr("microwave_door0_joint")
    for angle, is_open in ((0.0, False), (0.2, False), (0.8, True), (mw.open_angle, True)):
        mw.set_door_angle(e.sim, 0, angle)
        e.sim.forward()
        assert abs(e.sim.data.qpos[adr] - angle) < 1e-12 and abs(mw.door_angle(e.sim) - angle) < 1e-12
        assert mw.is_open(e.sim) == is_open == e.fixture_states()["microwave_door0_open"]
    badr = e.sim.model.get_joint_qpos_addr("microwave_button_joint")
    for depth, pressed in ((0.0, False), (0.002, False), (0.006, True)):
        mw.set_button_depth(e.sim, depth)
        assert abs(e.sim.data.qpos[badr] - depth) < 1e-12
        assert mw.button_pressed(e.sim) == pressed == e.fixture_states()["microwave_button_pressed"]
    mw.set_button_depth(e.sim, 0.0)


def test_microwave_button_press_pops_the_latched_door_open():
    env = cached_env("MicrowaveBreadsticks")
    env.reset(seed=0)
    e = env.unwrapped.sim_env
    mw = e.container
    mw.set_closed(e.sim)
    e.sim.forward()
    _hold_steps(env, 10)  # latched: the door spring holds it shut
    assert mw.latched(e.sim) and not mw.is_open(e.sim) and mw.door_angle(e.sim) < 0.01
    # press: push the button's slide joint in; the env's per-step fixture update sees it and releases the latch
    mw.set_button_depth(e.sim, 0.007)
    assert mw.button_pressed(e.sim) and e.fixture_states()["microwave_button_pressed"]
    mw.update(e.sim)  # what every env step does after the physics
    assert not mw.latched(e.sim)
    _hold_steps(env, 30)
    assert not mw.button_pressed(e.sim)  # the button springs back
    assert mw.is_open(e.sim) and abs(mw.door_angle(e.sim) - mw.open_angle) < 0.3  # the door swung open


def test_microwave_latches_a_door_pushed_shut():
    env = cached_env("MicrowaveBreadsticks")
    env.reset(seed=0)
    e = env.unwrapped.sim_env
    mw = e.container
    mw.set_open(e.sim, angle=0.1)  # released but not yet swung open: the spring takes it open
    _hold_steps(env, 30)
    assert mw.is_open(e.sim) and not mw.latched(e.sim)
    mw.set_door_angle(e.sim, 0, 0.02)  # pushed nearly shut (and held there) by the robot ...
    mw.update(e.sim)  # ... when the env's per-step fixture update runs: the latch catches it
    _hold_steps(env, 20)
    assert mw.latched(e.sim) and mw.door_angle(e.sim) < 0.03 and not mw.is_open(e.sim)  # stays shut


def test_cabinet_door_state_follows_its_hinge():
    env = cached_env("RelocateBowls")
    _, info = env.reset(seed=0)
    e = env.unwrapped.sim_env
    cab = e.container
    assert info["privileged"]["fixtures"]["cabinet_door0_open"]
    adr = e.sim.model.get_joint_qpos_addr("cabinet_door0_joint")
    for angle, is_open in ((0.0, False), (0.1, False), (1.0, True)):
        cab.set_door_angle(e.sim, 0, angle)
        e.sim.forward()
        assert abs(e.sim.data.qpos[adr] - angle) < 1e-12
        assert cab.is_open(e.sim) == is_open == e.fixture_states()["cabinet_door0_open"]
    _hold_steps(env, 10)  # no spring, no latch: the door stays where it was left
    assert abs(cab.door_angle(e.sim) - 1.0) < 0.02


def _bare_sim(*fixtures):
    """A MuJoCo model holding only these fixtures (no robot): cheap checks of their geometry and joints."""
    import xml.etree.ElementTree as ET

    import mujoco
    from robosuite.utils.binding_utils import MjSim

    root = ET.Element("mujoco")
    ET.SubElement(root, "option", timestep="0.005")
    worldbody = ET.SubElement(root, "worldbody")
    for fx in fixtures:
        fx.build(worldbody)
    sim = MjSim(mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode")))
    for fx in fixtures:
        fx.bind(sim)
    sim.forward()
    return sim


@pytest.mark.parametrize("yaw", [0.0, -0.45])
def test_two_door_cabinet_opens_outward_and_holds_a_shelf(yaw):
    from remembench.kitchen.fixtures import Cabinet

    cab = Cabinet("cab", (0.7, 0.0), width=0.40, depth=0.30, height=0.40, shelf_z=0.1, yaw=yaw, doors=2)
    sim = _bare_sim(cab)
    assert cab.num_doors == 2 and sim.data.ncon == 0  # closed doors do not touch the box
    for i in range(2):
        assert abs(cab.door_angle(sim, i)) < 1e-12 and not cab.is_open(sim, i)
    for i in range(2):
        cab.set_door_angle(sim, i, np.pi / 2)
    sim.forward()
    assert all(cab.is_open(sim, i) for i in range(2)) and sim.data.ncon == 0  # open doors clear the box
    front = -cab.depth / 2
    for i in range(2):
        # the slab of an open door stands in front of the box, beside (not across) the opening
        x, y = cab.to_local(sim.data.get_geom_xpos(f"cab_door{i}_slab"))
        assert x < front - 0.1 and abs(y) > cab.width / 2 - 0.01
        # the push point is just off the outer face, on the side away from the opening
        p = cab.to_local([*cab.push_point(i, np.pi / 2, 0.15, 0.03), 0])
        assert abs(abs(p[1]) - (cab.width / 2 + cab.door_thickness + 0.03)) < 1e-9
    shelf = sim.data.get_geom_xpos("cab_shelf")
    above = np.array([*cab.to_world((0.0, 0.05)), cab.shelf_top + 0.02])
    assert cab.on_shelf(above) and not cab.on_shelf(above - [0, 0, 0.05]) and cab.contains(above - [0, 0, 0.05])
    assert abs(shelf[2] + cab.wall / 2 - cab.shelf_top) < 1e-9
    assert not cab.contains(np.array([*cab.to_world((front - 0.05, 0.0)), cab.shelf_top + 0.02]))
