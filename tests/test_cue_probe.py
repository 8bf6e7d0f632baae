"""benchmarks/probe_cue_legibility.py: replayed labels are the task's own, and the probe can fail."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from _benchmark_helpers import load_benchmark
from _remembench_helpers import cached_env

probe = load_benchmark("probe_cue_legibility")

TASK = "RetrieveFruit"
SEED = 123


@pytest.fixture(scope="module")
def recorded_demo(tmp_path_factory):
    """One expert episode recorded like the collector does (states before each action), with its
    per-step flags as the live env reported them."""
    import remembench

    env = cached_env(TASK)
    obs, info = env.reset(seed=SEED)
    expert = remembench.make_expert(env, seed=SEED)
    expert.reset(obs, info)
    states, actions, live = [], [], []
    for _ in range(env.unwrapped.horizon):
        states.append(env.unwrapped.get_state())
        live.append((info["cue_window"], info["decision_step"] and not expert.committed, info["memory_class"]))
        a = expert.act(obs, info)
        actions.append(a)
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    assert info["success"], "the expert must solve the recorded episode"
    path = tmp_path_factory.mktemp("cue") / "demo.hdf5"
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        g["actions"], g["states"] = np.stack(actions), np.stack(states)
        g.attrs["ep_meta"] = json.dumps({"seed": SEED, "task": TASK, "variant": "lite", "expert_noise": 0.0})
    return path, live


def test_replay_labels_match_the_live_episode(recorded_demo):
    path, live = recorded_demo
    with h5py.File(path, "r") as f:
        labels = probe.replay_labels(cached_env(TASK), f["data/demo_0"])
    assert labels["cue_window"].tolist() == [c for c, _, _ in live]
    assert labels["decision_step"].tolist() == [d for _, d, _ in live]
    assert labels["cue_window"][0] and labels["decision_step"].any()
    # the probe's decision steps stop where the expert commits, long before the episode ends
    assert np.flatnonzero(labels["decision_step"]).max() < len(live) - 20


def test_replay_of_an_altered_demo_stops_with_the_step(recorded_demo, tmp_path):
    path, _ = recorded_demo
    bad = tmp_path / "bad.hdf5"
    with h5py.File(path, "r") as src, h5py.File(bad, "w") as f:
        g = f.create_group("data/demo_0")
        a = src["data/demo_0/actions"][()]
        a[5] = -a[5] + 0.5  # one action no longer the one that produced the recorded states
        g["actions"], g["states"] = a, src["data/demo_0/states"][()]
        g.attrs["ep_meta"] = src["data/demo_0"].attrs["ep_meta"]
    with h5py.File(bad, "r") as f, pytest.raises(probe.ReplayError, match="at step 6"):
        probe.replay_labels(cached_env(TASK), f["data/demo_0"])


def test_ridge_probe_reads_a_visible_class_and_not_a_hidden_one():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(30), 4)
    y = np.repeat(rng.integers(3, size=30), 4)  # one class per episode, as a memory variable
    noise = rng.normal(size=(len(y), 20))
    visible = noise.copy()
    visible[np.arange(len(y)), y] += 3.0  # each class lights up its own feature
    assert probe.ridge_probe_accuracy(visible, y, groups) > 0.9
    assert probe.ridge_probe_accuracy(noise, y, groups) < 0.6  # held-out episodes: near chance (1/3)


def test_probe_end_to_end_on_collected_demos(retrievefruit_demos):
    """collect -> feature cache -> replay labels -> probe: every phase reports its samples and scores."""
    r = probe.probe(retrievefruit_demos, "patch4", every=16)
    assert r["task"] == TASK and r["demos"] == 3 and r["chance"] == 1 / 3
    gap = r["cue_to_decision_steps"]
    assert 0 < gap["min"] <= gap["median"] <= gap["max"] < 420
    for phase in ("cue_window", "decision_step"):
        row = r["phases"][phase]
        assert row["demos"] == 3 and row["samples"] >= 3
        scores = [v for k, v in row.items() if k not in ("samples", "demos")]
        assert len(scores) == 3 and all(np.isnan(s) or 0.0 <= s <= 1.0 for s in scores)


def test_retrieveoil_layout_probe_reads_a_painted_layout(tmp_path):
    """The frame-level RetrieveOil probe: a layout written into the pixels is read on held-out demos."""
    from _features_helpers import write_demo_file

    layout_probe = load_benchmark("probe_retrieveoil_layout")
    path = write_demo_file(tmp_path / "ro.hdf5", lengths=(20,) * 15, image_size=16)
    rng = np.random.default_rng(0)
    with h5py.File(path, "r+") as f:
        for d in f["data"]:
            order = rng.permutation(3)
            g = f["data"][d]
            g.attrs["ep_meta"] = json.dumps({"task": "RetrieveOil", "params": {
                "layout": {str(k): layout_probe.BOTTLES[int(b)] for k, b in enumerate(order)}}})
            olive_drawer = int(np.flatnonzero(order == 0)[0])
            img = rng.integers(0, 40, g["obs/robot0_agentview_center_image"].shape).astype(np.uint8)
            img[..., olive_drawer] += 150  # the olive oil's drawer tints the image (one colour per drawer)
            g["obs/robot0_agentview_center_image"][...] = img
    r = layout_probe.layout_probe(path, "patch4")
    assert r["accuracy"]["robot0_agentview_center"]["olive oil"] > 0.9
    with h5py.File(path, "r+") as f:
        f["data/demo_0"].attrs["ep_meta"] = json.dumps({"task": "CookMeat", "params": {}})
    with pytest.raises(ValueError, match="not RetrieveOil"):
        layout_probe.layout_probe(path, "patch4")
