"""benchmarks/probe_policy_memory.py: phases come from the replayed episode, the representation is the one
closed-loop streaming computes, and the probe reads a class only where it is there."""

from __future__ import annotations

from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import torch

from _benchmark_helpers import load_benchmark
from _policy_helpers import stream

probe = load_benchmark("probe_policy_memory")

TASK = "RetrieveFruit"


@pytest.fixture(scope="module")
def demos(retrievefruit_demos):
    return retrievefruit_demos, ["demo_0", "demo_1"]


def test_phases_follow_each_other_and_carry_counts_from_the_last_sight(demos):
    path, keys = demos
    labels, k, meta = probe.phase_labels(path, keys)
    assert k == 3 and meta["task"] == TASK
    for d in keys:
        phase, since, cls = labels[d]["phase"], labels[d]["since"], labels[d]["memory_class"]
        cue_at, carry, decision = (np.flatnonzero(phase == p) for p in range(3))
        assert len(cue_at) and len(carry) and len(decision)
        assert cue_at.max() < carry.min() and carry.max() < decision.min()
        assert (phase[decision.max() + 1:] == -1).all()  # after the decision nothing is probed
        assert np.array_equal(carry, np.arange(carry[0], carry[-1] + 1))  # one unbroken stretch
        assert np.array_equal(since[carry], np.arange(1, len(carry) + 1)) and (since[phase != 1] == -1).all()
        assert (cls[phase >= 0] >= 0).all()


def test_head_inputs_are_what_closed_loop_streaming_computes(demos, monkeypatch):
    """One whole-demo window, at the policy's stride, gives the head the same input that streaming over
    steps 0, s, 2s, ... does, also beyond the policy's memory budget n."""
    from prism.data.sampler import HistoryDataset
    from prism.evaluate import Checkpoint
    from prism.policies import make_policy

    path, keys = demos
    stride, n = 4, 3
    ds = HistoryDataset(path, encoder_id="patch4", memory_steps=n, memory_stride=stride, chunk_size=8)
    torch.manual_seed(0)
    policy = make_policy("prism", **{**ds.policy_overrides(), "memory_steps": n}, d_model=32, n_heads=2,
                         n_layers=3, head_hidden=32).eval()
    adapter = SimpleNamespace(encoder_id="patch4", state_keys=ds.state_keys, cameras=list(ds.cameras),
                              text_encoder=None)
    ds.close()
    monkeypatch.setattr(Checkpoint, "load", classmethod(lambda cls, p: Checkpoint(p, policy, adapter, stride, [TASK])))
    reps, info = probe.head_inputs("run", path, keys)
    assert info["memory_stride"] == stride and info["memory_steps"] == n
    with h5py.File(path, "r") as f:
        lengths = {d: f[f"data/{d}/actions"].shape[0] for d in keys}
    for d in keys:
        steps, feats = reps[d]
        assert np.array_equal(steps, np.arange(0, lengths[d], stride))
        assert feats.shape == (len(steps), 32)
    # streaming the same observations step by step gives the chunks the head makes of these inputs
    whole = HistoryDataset(path, encoder_id="patch4", memory_steps=len(reps["demo_1"][0]), memory_stride=stride,
                           chunk_size=8, windows="cover", demos=["demo_1"])
    item = next(whole[i] for i in range(len(whole)) if whole.window(i)[1] % stride == 0)
    assert bool(item["observation.previous_action_is_pad"])  # the window starts at the episode start
    batch = {k: v[None] for k, v in item.items() if not k.startswith("observation.previous_action")}
    with torch.no_grad():
        streamed = stream(policy, batch)[0]
        from_probe = policy.normalizer.unaction(policy.head(torch.from_numpy(reps["demo_1"][1])[None])[0])[0]
    assert len(streamed) > n  # the check reaches past the memory budget
    torch.testing.assert_close(from_probe, streamed, rtol=1e-4, atol=1e-5)
    # read="actions": the first stride-many actions the head predicts there (normalised), as executed
    acts, info = probe.head_inputs("run", path, keys, read="actions")
    assert info["read"] == "actions" and acts["demo_1"][1].shape == (len(reps["demo_1"][0]), stride * policy.config.action_dim)
    executed = policy.normalizer.action(streamed[:, :stride]).flatten(1)
    torch.testing.assert_close(torch.from_numpy(acts["demo_1"][1]), executed, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="read must be one of"):
        probe.head_inputs("run", path, keys, read="gates")


def _synthetic(n_demos: int = 30, seed: int = 0):
    """Demos whose representation shows the class while the cue is in view and early in the carry, and
    is noise from then on."""
    rng = np.random.default_rng(seed)
    labels, reps, keys = {}, {}, []
    for i in range(n_demos):
        d, c = f"demo_{i}", i % 3
        phase = np.array([0] * 40 + [1] * 64 + [2] * 16)
        since = np.where(phase == 1, np.cumsum(phase == 1), -1)
        labels[d] = {"phase": phase, "since": since, "memory_class": np.full(len(phase), c)}
        steps = np.arange(0, len(phase), 4)
        feats = rng.normal(size=(len(steps), 8))
        shown = (phase[steps] == 0) | ((phase[steps] == 1) & (since[steps] <= 32))
        feats[shown, c] += 4.0
        reps[d] = (steps, feats)
        keys.append(d)
    return keys, labels, reps


def test_probe_reads_the_class_where_it_is_held_and_not_after(monkeypatch):
    keys, labels, reps = _synthetic()
    monkeypatch.setattr(probe, "head_inputs", lambda ck, ds, demos, read: (reps, {"policy": "fake", "memory_steps": 1,
                                                                                "memory_stride": 4}))
    r = probe.probe_checkpoint("run", "data", keys, labels, carry_bin=32)
    ph = r["phases"]
    assert ph["cue"]["accuracy"] > 0.95 and ph["decision"]["accuracy"] < 0.6
    assert ph["decision"]["samples"] == 30 * 4 and ph["decision"]["demos"] == 30
    curve = r["carry_by_time"]
    assert [(c["since_from"], c["since_to"]) for c in curve] == [(1, 32), (33, 64)]
    assert curve[0]["accuracy"] > 0.95 and curve[1]["accuracy"] < 0.6


def test_a_call_is_a_decision_call_when_its_actions_execute_a_decision_step():
    #                 cue.....  carry......  decision (shorter than the stride, between two calls)
    phase = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, -1, -1, -1, -1, -1])
    steps = np.arange(0, 16, 4)
    assert probe.call_phases(phase, steps, 4).tolist() == [0, 1, 2, -1]
    assert probe.call_phases(phase, steps, 1).tolist() == [0, 1, 1, -1]  # stride 1: only the step itself


def test_too_few_held_out_demos_are_refused(demos):
    path, _ = demos
    with pytest.raises(SystemExit, match="at least 10 held-out demos"):
        probe.demo_keys(path, 0, None)


def test_replayed_labels_are_cached_and_read_back_without_replaying(demos, tmp_path, monkeypatch):
    path, keys = demos
    cache = tmp_path / "labels.npz"
    first, k, _ = probe.phase_labels(path, keys[:1], cache)
    assert cache.exists()
    replayed = []
    real = probe.cue.replay_labels
    monkeypatch.setattr(probe.cue, "replay_labels", lambda env, demo: replayed.append(demo.name) or real(env, demo))
    # demo_0 comes from the cache, demo_1 is replayed and added
    labels, k2, meta = probe.phase_labels(path, keys, cache)
    assert replayed == ["/data/demo_1"] and k2 == k == 3 and meta["task"] == TASK
    for field in ("phase", "since", "memory_class"):
        assert np.array_equal(labels["demo_0"][field], first["demo_0"][field])
    again, _, _ = probe.phase_labels(path, keys, cache)
    assert replayed == ["/data/demo_1"]  # nothing replayed the third time
    for d in keys:
        for field in ("phase", "since", "memory_class"):
            assert np.array_equal(again[d][field], labels[d][field])


def test_a_label_cache_for_another_file_or_code_is_not_used_nor_one_that_cannot_be_written(demos, tmp_path, monkeypatch):
    path, keys = demos
    cache = tmp_path / "labels.npz"
    probe.phase_labels(path, keys[:1], cache)
    replayed = []
    real = probe.cue.replay_labels
    monkeypatch.setattr(probe.cue, "replay_labels", lambda env, demo: replayed.append(demo.name) or real(env, demo))
    monkeypatch.setattr(probe, "label_cache_key", lambda dataset: "another file or another ReMemBench")
    probe.phase_labels(path, keys[:1], cache)
    assert replayed == ["/data/demo_0"]
    cache.write_bytes(b"not an npz")  # a corrupt cache is replayed over, not trusted
    probe.phase_labels(path, keys[:1], cache)
    assert replayed == ["/data/demo_0"] * 2
    # a cache that cannot be written (a read-only dataset folder) costs the cache, not the labels
    unwritable = tmp_path / "no_such_folder" / "labels.npz"
    labels, k, _ = probe.phase_labels(path, keys[:1], unwritable)
    assert replayed == ["/data/demo_0"] * 3 and k == 3 and set(labels) == {"demo_0"}
    assert not unwritable.parent.exists()


def test_the_label_cache_key_follows_the_file(tmp_path):
    data = tmp_path / "demos.hdf5"
    data.write_bytes(b"x" * 10)
    before = probe.label_cache_key(data)
    assert probe.label_cache_key(data) == before
    data.write_bytes(b"x" * 11)
    assert probe.label_cache_key(data) != before
