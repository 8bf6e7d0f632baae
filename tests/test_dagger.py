"""`prism dagger`: a trained policy drives a real ReMemBench episode, the expert labels and finishes it.

One tiny PRISM trained for a few steps on three real RetrieveFruit demos drives the first steps of a
real lite episode; the file it writes trains again beside the expert demos (``data.extra_paths``).
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from _policy_helpers import tiny_training_run
from prism.dagger import PolicyDriver, collect_dagger, dagger_summary, make_driver
from prism.data.hdf5 import DemoFile
from prism.data.sampler import HistoryDataset
from prism.evaluate import EvaluationError
from remembench.collect import CollectionError


@pytest.fixture(scope="module")
def tiny_policy(retrievefruit_demos, tmp_path_factory):
    policy_dir, _ = tiny_training_run(tmp_path_factory.mktemp("dagger_runs"), retrievefruit_demos, model={}, data={})
    return policy_dir


def test_the_policy_drives_then_the_expert_finishes_and_the_file_trains(tiny_policy, retrievefruit_demos, tmp_path):
    out = collect_dagger(tiny_policy, "RetrieveFruit", 1, tmp_path / "dagger.hdf5", seed=2, handover=(0.05, 0.1),
                         perturb=0.15, progress=False)
    DemoFile(out).validate()
    with h5py.File(out, "r") as f:
        g = f["data/demo_0"]
        labels, executed = g["actions"][()], g["executed_actions"][()]
        meta = json.loads(g.attrs["ep_meta"])
        assert g["obs/robot0_agentview_center_image"].shape[1:] == (32, 32, 3), "the policy's camera size"
    k = meta["handover_step"]
    assert meta["success"] and meta["driver"] == "prism.dagger:make_driver"
    assert 21 <= k <= 42 < len(labels), "handover within 5-10 % of the 420-step horizon, the expert finishes"
    assert json.loads(meta["driver_args"])["checkpoint"] == str(tiny_policy.resolve())
    # before K the policy's actions ran, not the expert's labels; after K the (perturbed) expert's
    assert np.abs(executed[:k] - labels[:k]).max() > 0.05
    np.testing.assert_array_equal(executed[k:, 3:], labels[k:, 3:])
    summary = dagger_summary(out)
    assert summary["episodes"] == 1 and summary["handover_range"] == [k, k] and summary["policy_finished"] == 0
    assert summary["failed_attempts"] == meta["attempt"]
    assert summary["policy_step_share"] == pytest.approx(k / len(labels))
    with pytest.raises(ValueError, match="not collected with a driver"):
        dagger_summary(retrievefruit_demos)
    # the policy acts as in evaluation: one chunk every memory_stride (2) steps, replayed step by step
    driver = make_driver(None, meta["driver_args"])
    assert isinstance(driver, PolicyDriver) and driver.agent.stride == 2
    # HG-DAgger's rule: only the steps from the handover on are targets; the policy's steps are context
    kw = dict(encoder_id="patch4", memory_steps=4, memory_stride=2, chunk_size=3, text_dim=32, windows="cover")
    masked = HistoryDataset(out, supervise_from_handover=True, **kw)
    plain = HistoryDataset(out, **kw)
    plain_at = {plain.window(i)[1]: i for i in range(len(plain))}
    checked = 0
    for i in range(len(masked)):
        _, t = masked.window(i)
        assert t + 2 >= k, "a window whose every chunk ends before the handover has no target: dropped"
        item, same = masked[i], plain[plain_at[t]]
        steps = plain.memory_steps_of(t)[:, None] + np.arange(3)[None]
        # the driver's actions are history, not padding: the previous-action input still sees them
        assert torch.equal(item["action_is_pad"], same["action_is_pad"])
        np.testing.assert_array_equal(item["action_is_context"].numpy(), (steps < k) & ~same["action_is_pad"].numpy())
        checked += int((steps < k).any() and (steps >= k).any())
    assert checked > 0, "some windows straddle the handover"
    assert len(masked) < len(plain) and min(plain_at) < k - 2, "windows before the handover were dropped"
    expert_kw = dict(kw, windows="every-step")
    e_masked, e_plain = HistoryDataset(retrievefruit_demos, supervise_from_handover=True, **expert_kw), \
        HistoryDataset(retrievefruit_demos, **expert_kw)
    for i in (0, len(e_plain) // 2, len(e_plain) - 1):  # expert demos: no handover, every step supervised
        assert torch.equal(e_masked[i]["action_is_pad"], e_plain[i]["action_is_pad"])
        assert not e_masked[i]["action_is_context"].any()
    assert len(e_masked) == len(e_plain)
    # expert demos and policy-then-expert episodes train together
    policy_dir, rows = tiny_training_run(tmp_path / "runs", retrievefruit_demos, model={},
                                         data={"extra_paths": [str(out)], "val_demos": 0,
                                               "supervise_from_handover": True})
    assert (policy_dir / "model.safetensors").exists() and np.isfinite(rows[-1]["loss"])


def test_replan_has_the_expert_take_over_from_the_scene(tiny_policy, tmp_path):
    """--replan: the expert re-plans at the handover (recorded), the episode still ends in success, and
    the file keeps the same layout; a task whose expert cannot re-plan is refused before any episode."""
    out = collect_dagger(tiny_policy, "RetrieveFruit", 1, tmp_path / "replan.hdf5", seed=2, handover=(0.1, 0.12),
                         replan=True, progress=False)
    DemoFile(out).validate()
    with h5py.File(out, "r") as f:
        meta = json.loads(f["data/demo_0"].attrs["ep_meta"])
        n = f["data/demo_0/actions"].shape[0]
    assert meta["success"] and meta["replan"] is True and 42 <= meta["handover_step"] < n
    with pytest.raises(CollectionError, match="cannot re-plan from the scene"):
        collect_dagger(tiny_policy, "CookMeat", 1, tmp_path / "cook.hdf5", replan=True, allow_other_task=True,
                       progress=False)


def test_bad_input_is_refused_before_any_episode(tiny_policy, tmp_path):
    with pytest.raises(EvaluationError, match="was trained on"):
        collect_dagger(tiny_policy, "CookMeat", 1, tmp_path / "a.hdf5", progress=False)
    with pytest.raises(CollectionError, match="handover"):
        collect_dagger(tiny_policy, "RetrieveFruit", 1, tmp_path / "b.hdf5", handover=(0.9, 0.1), progress=False)
    with pytest.raises((EvaluationError, FileNotFoundError)):
        collect_dagger(tmp_path / "no_such_policy", "RetrieveFruit", 1, tmp_path / "c.hdf5", progress=False)
    assert not (tmp_path / "a.hdf5").exists() and not (tmp_path / "b.hdf5.parts").exists()
    stale = json.dumps({"checkpoint": str(tiny_policy), "weights_sha256": "0" * 64})
    with pytest.raises(EvaluationError, match="changed since this collection started"):
        make_driver(None, stale)
