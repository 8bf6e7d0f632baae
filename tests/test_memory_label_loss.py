"""The privileged memory-label loss (PolicyConfig.memory_label_weight, data.memory_labels): the
dataset hands each window its episode's memory class, the loss is a cross-entropy over unpadded
steps, its gradient teaches the backbone to carry a class seen once, and misuse is refused."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import pytest
import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).parent))
from _features_helpers import write_demo_file  # noqa: E402
from _policy_helpers import assert_reloads_with_head, fit, random_batch, tiny_training_run  # noqa: E402

from prism.config import ConfigError  # noqa: E402
from prism.data.sampler import HistoryDataset  # noqa: E402
from prism.policies.base import BatchError  # noqa: E402
from prism.policies.registry import load_policy, make_policy  # noqa: E402
from prism.run_config import RunConfig  # noqa: E402

torch.set_num_threads(1)
TINY = dict(d_model=32, n_layers=3, n_heads=2, head_hidden=32, state_dim=3, action_dim=2, cameras=(),
            chunk_size=2, text_dim=8, memory_steps=8, use_language=False)


def _meta(path: Path, fields: dict[str, dict]) -> Path:
    """Add ``fields[demo]`` to each listed demo's ep_meta."""
    with h5py.File(path, "r+") as f:
        for demo, extra in fields.items():
            meta = json.loads(f["data"][demo].attrs["ep_meta"])
            f["data"][demo].attrs["ep_meta"] = json.dumps({**meta, **extra})
    return path


def _label(path: Path, classes: dict[str, int]) -> Path:
    return _meta(path, {demo: {"memory_class": value} for demo, value in classes.items()})


def _ds(path, **kw):
    return HistoryDataset(path, memory_steps=4, memory_stride=2, chunk_size=3, text_dim=32, **kw)


def test_every_window_carries_its_episodes_memory_class(tmp_path):
    path = _label(write_demo_file(tmp_path / "d.hdf5", lengths=(9, 6, 5)), {"demo_0": 2, "demo_1": 0, "demo_2": 2})
    ds = _ds(path, memory_labels=True)
    for i in range(len(ds)):
        demo, _ = ds.window(i)
        assert int(ds[i]["memory_class"]) == {"demo_0": 2, "demo_1": 0, "demo_2": 2}[demo]
    assert ds.policy_overrides()["memory_classes"] == 3
    batch = next(iter(DataLoader(ds, batch_size=4)))
    assert batch["memory_class"].shape == (4,) and batch["memory_class"].dtype == torch.int64
    plain = _ds(path)
    assert "memory_class" not in plain[0] and "memory_classes" not in plain.policy_overrides()


def test_the_class_count_is_the_tasks_not_the_largest_class_the_demos_show(tmp_path):
    """Recorded num_choices sizes the head even when the training demos miss a class; a file
    without it falls back to the largest class seen + 1; contradictions are refused."""
    path = _meta(write_demo_file(tmp_path / "d.hdf5", lengths=(5, 5)),
                 {"demo_0": {"memory_class": 0, "num_choices": 4}, "demo_1": {"memory_class": 2, "num_choices": 4}})
    assert _ds(path, memory_labels=True).policy_overrides()["memory_classes"] == 4
    _label(path, {"demo_1": 5})
    with pytest.raises(ValueError, match=r"memory class 5 is out of range.*num_choices'\] = 4"):
        _ds(path, memory_labels=True)
    old = _label(write_demo_file(tmp_path / "old.hdf5", lengths=(5, 5)), {"demo_0": 0, "demo_1": 2})
    assert _ds(old, memory_labels=True).policy_overrides()["memory_classes"] == 3
    _meta(old, {"demo_0": {"num_choices": 3}, "demo_1": {"num_choices": 4}})
    with pytest.raises(ValueError, match=r"disagree on the number of memory classes.*\[3, 4\]"):
        _ds(old, memory_labels=True)


def test_data_without_memory_labels_is_refused_by_name(tmp_path):
    path = _label(write_demo_file(tmp_path / "d.hdf5", lengths=(5, 5)), {"demo_0": 1})
    with pytest.raises(ValueError, match=r"demo_1 has no memory label.*remembench collect"):
        _ds(path, memory_labels=True)


def test_loss_is_the_cross_entropy_over_unpadded_labelled_steps():
    torch.manual_seed(0)
    policy = make_policy("prism", **TINY, memory_label_weight=0.5, memory_classes=3).eval()
    batch = random_batch(policy.config, batch_size=3, steps=5)
    pad = torch.zeros(3, 5, dtype=torch.bool)
    pad[0, :2] = True
    batch["observation.state_is_pad"] = pad
    batch["memory_class"] = torch.tensor([1, -1, 2])       # the second row has no label
    loss, metrics = policy(batch)
    feats, _ = policy._encode_batch(batch)
    logits = policy.memory_label_head(torch.cat([feats[0, 2:], feats[2]]))
    expected = torch.nn.functional.cross_entropy(logits, torch.tensor([1] * 3 + [2] * 5))
    assert metrics["memory_label_loss"] == pytest.approx(float(expected.detach()), rel=1e-5)
    assert metrics["loss"] == pytest.approx(metrics["bc_loss"] + 0.5 * metrics["memory_label_loss"], rel=1e-5)
    loss.backward()
    assert policy.memory_label_head.weight.grad.abs().sum() > 0
    off = make_policy("prism", **TINY)
    assert off.memory_label_head is None and "memory_label_loss" not in off(batch)[1]


def test_its_gradient_teaches_the_memory_to_carry_a_class_seen_once():
    """The class shows in the state at step 0 only; after training, the readout at the last step
    (5 steps later) names it: the loss reaches the backbone's memory, not just the head."""
    torch.manual_seed(0)
    policy = make_policy("prism", **TINY, memory_label_weight=1.0, memory_classes=3)
    g = torch.Generator().manual_seed(1)

    def batch(n=48):
        b = random_batch(policy.config, batch_size=n, steps=6, seed=int(torch.randint(0, 10**6, (1,), generator=g)))
        label = torch.randint(0, 3, (n,), generator=g)
        b["observation.state"] = 0.1 * b["observation.state"]
        b["observation.state"][:, 0, 0] = label.float() - 1.0  # the cue, at the first step only
        b["memory_class"] = label
        return b, label

    def last_step_accuracy():
        b, label = batch(300)
        with torch.no_grad():
            feats, _ = policy._encode_batch(b)
            return float((policy.memory_label_head(feats[:, -1]).argmax(-1) == label).float().mean())

    before = last_step_accuracy()
    fit(policy, lambda: batch()[0])
    after = last_step_accuracy()
    assert before < 0.5 and after > 0.9, (before, after)


def test_a_saved_policy_keeps_the_head_and_still_acts(tmp_path):
    torch.manual_seed(0)
    policy = make_policy("prism", **TINY, memory_label_weight=1.0, memory_classes=4)
    assert_reloads_with_head(policy, "memory_label_head", tmp_path / "p")


def test_misuse_is_refused_before_any_work():
    with pytest.raises(ConfigError, match="data.memory_labels=true"):
        RunConfig.from_dict({"model": {"policy": "prism", "memory_label_weight": 1.0}, "data": {"path": "x.hdf5"}})
    with pytest.raises(ConfigError, match="memory_classes >= 2"):
        make_policy("prism", **TINY, memory_label_weight=1.0)
    with pytest.raises(ConfigError, match="memory_label_weight must be a finite number >= 0"):
        make_policy("prism", **TINY, memory_label_weight=-1.0, memory_classes=3)
    policy = make_policy("prism", **TINY, memory_label_weight=1.0, memory_classes=3)
    batch = random_batch(policy.config, batch_size=2, steps=4)
    with pytest.raises(BatchError, match="'memory_class'.*data.memory_labels=true"):
        policy(batch)
    with pytest.raises(BatchError, match=r"outside -1\.\.2"):
        policy({**batch, "memory_class": torch.tensor([0, 3])})
    with pytest.raises(BatchError, match=r"expected \(2,\) integers"):
        policy({**batch, "memory_class": torch.tensor([0.0, 1.0])})


def test_prism_train_reads_the_labels_and_logs_the_loss(tmp_path):
    path = _label(write_demo_file(tmp_path / "d.hdf5", lengths=(9, 8, 7, 6)),
                  {"demo_0": 0, "demo_1": 2, "demo_2": 1, "demo_3": 0})
    policy_dir, rows = tiny_training_run(tmp_path / "runs", path, model={"memory_label_weight": 0.5},
                                         data={"memory_labels": True})
    config = json.loads((policy_dir / "config.json").read_text())["config"]
    assert config["memory_classes"] == 3 and config["memory_label_weight"] == 0.5
    logged = [r for r in rows if "memory_label_loss" in r]
    assert logged and all(r["memory_label_loss"] > 0 for r in logged)
    assert any("val_memory_label_loss" in r for r in rows)  # the held-out demo is scored on it too
    assert load_policy(policy_dir).memory_label_head.out_features == 3
