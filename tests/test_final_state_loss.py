"""The hindsight final-state loss (PolicyConfig.final_state_weight, data.final_states): the dataset
hands each window its episode's last proprio state, the loss is a normalised squared error over
unpadded steps, its gradient teaches the backbone to carry a cue seen once, and misuse is refused."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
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


def _ds(path, **kw):
    return HistoryDataset(path, memory_steps=4, memory_stride=2, chunk_size=3, text_dim=32, **kw)


def test_every_window_carries_its_episodes_last_state(tmp_path):
    path = write_demo_file(tmp_path / "d.hdf5", lengths=(9, 6, 5))
    ds = _ds(path, final_states=True)
    last = {}
    for i, demo in enumerate(ds.demo_keys):
        off, n = int(ds._offsets[i]), int(ds._lengths[i])
        last[demo] = ds._state[off + n - 1]
    assert len({tuple(v) for v in last.values()}) == 3  # the demos end in different states
    for i in range(len(ds)):
        demo, t = ds.window(i)
        np.testing.assert_array_equal(ds[i]["final_state"].numpy(), last[demo])
    batch = next(iter(DataLoader(ds, batch_size=4)))
    assert batch["final_state"].shape == (4, ds.state_dim) and batch["final_state"].dtype == torch.float32
    assert "final_state" not in _ds(path)[0]


def test_data_without_state_keys_is_refused(tmp_path):
    path = write_demo_file(tmp_path / "d.hdf5", lengths=(5, 5))
    with pytest.raises(ValueError, match="final_states needs proprio state keys"):
        _ds(path, state_keys=[], final_states=True)


def test_loss_is_the_normalised_squared_error_over_unpadded_steps():
    torch.manual_seed(0)
    policy = make_policy("prism", **TINY, final_state_weight=0.5).eval()
    policy.normalizer.state_mean.fill_(1.0)
    policy.normalizer.state_std.fill_(2.0)
    batch = random_batch(policy.config, batch_size=3, steps=5)
    pad = torch.zeros(3, 5, dtype=torch.bool)
    pad[0, :2] = True
    batch["observation.state_is_pad"] = pad
    batch["final_state"] = torch.randn(3, 3)
    loss, metrics = policy(batch)
    feats, _ = policy._encode_batch(batch)
    target = (batch["final_state"] - 1.0) / 2.0
    pred = policy.final_state_head(torch.cat([feats[0, 2:], feats[1], feats[2]]))
    rows = torch.cat([target[0].expand(3, 3), target[1].expand(5, 3), target[2].expand(5, 3)])
    expected = ((pred - rows) ** 2).mean()
    assert metrics["final_state_loss"] == pytest.approx(float(expected.detach()), rel=1e-5)
    assert metrics["loss"] == pytest.approx(metrics["bc_loss"] + 0.5 * metrics["final_state_loss"], rel=1e-5)
    loss.backward()
    assert policy.final_state_head.weight.grad.abs().sum() > 0
    off = make_policy("prism", **TINY)
    assert off.final_state_head is None and "final_state_loss" not in off(batch)[1]


def test_its_gradient_teaches_the_memory_to_carry_where_the_episode_ends():
    """Where the episode ends (one of three spots) shows in the state at step 0 only; after training
    the prediction at the last step (5 steps later) lands on the right spot: the loss reaches the
    backbone's memory, not just the head."""
    torch.manual_seed(0)
    policy = make_policy("prism", **TINY, final_state_weight=1.0)
    g = torch.Generator().manual_seed(1)
    spots = torch.tensor([[-1.0, 0.0, 1.0], [0.0, 1.0, -1.0], [1.0, -1.0, 0.0]])

    def batch(n=48):
        b = random_batch(policy.config, batch_size=n, steps=6, seed=int(torch.randint(0, 10**6, (1,), generator=g)))
        spot = torch.randint(0, 3, (n,), generator=g)
        b["observation.state"] = 0.1 * b["observation.state"]
        b["observation.state"][:, 0, 0] = spot.float() - 1.0  # the cue, at the first step only
        b["final_state"] = spots[spot]
        return b, spot

    def last_step_accuracy():
        b, spot = batch(300)
        with torch.no_grad():
            feats, _ = policy._encode_batch(b)
            pred = policy.final_state_head(feats[:, -1])
        nearest = torch.cdist(pred, spots).argmin(-1)
        return float((nearest == spot).float().mean())

    before = last_step_accuracy()
    fit(policy, lambda: batch()[0])
    after = last_step_accuracy()
    assert before < 0.6 and after > 0.9, (before, after)


def test_a_saved_policy_keeps_the_head_and_acts_without_the_target(tmp_path):
    torch.manual_seed(0)
    policy = make_policy("prism", **TINY, final_state_weight=1.0)
    assert_reloads_with_head(policy, "final_state_head", tmp_path / "p")


def test_misuse_is_refused_before_any_work():
    with pytest.raises(ConfigError, match="data.final_states=true"):
        RunConfig.from_dict({"model": {"policy": "prism", "final_state_weight": 1.0}, "data": {"path": "x.hdf5"}})
    with pytest.raises(ConfigError, match="final_state_weight must be a finite number >= 0"):
        make_policy("prism", **TINY, final_state_weight=float("nan"))
    policy = make_policy("prism", **TINY, final_state_weight=1.0)
    batch = random_batch(policy.config, batch_size=2, steps=4)
    with pytest.raises(BatchError, match="'final_state'.*data.final_states=true"):
        policy(batch)
    with pytest.raises(BatchError, match=r"'final_state' has shape \(2, 4\), expected \(2, 3\)"):
        policy({**batch, "final_state": torch.zeros(2, 4)})
    with pytest.raises(BatchError, match="final_state"):
        policy({**batch, "final_state": torch.tensor([[0.0, float("nan"), 0.0], [0.0, 0.0, 0.0]])})


def test_prism_train_reads_the_final_states_and_logs_the_loss(tmp_path):
    path = write_demo_file(tmp_path / "d.hdf5", lengths=(9, 8, 7, 6))
    policy_dir, rows = tiny_training_run(tmp_path / "runs", path, model={"final_state_weight": 0.5},
                                         data={"final_states": True})
    config = json.loads((policy_dir / "config.json").read_text())["config"]
    assert config["final_state_weight"] == 0.5
    logged = [r for r in rows if "final_state_loss" in r]
    assert logged and all(r["final_state_loss"] > 0 for r in logged)
    assert any("val_final_state_loss" in r for r in rows)  # the held-out demo is scored on it too
    assert load_policy(policy_dir).final_state_head.out_features == load_policy(policy_dir).config.state_dim
