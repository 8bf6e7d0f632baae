"""What every registered architecture must do, PRISM, baselines and ablations alike.

Parametrized over ``prism.available_policies()``: construct, forward/backward, loss decreases
on a tiny fixed dataset, causality and the previous-action token, streaming equals the batch
forward (for recurrent state: its own sequential forward over the whole history), start
padding, save/load, bounded streaming state; then parameter parity at the default size and
one test per ablation / baseline switch showing it changes the computation it names.
PRISM-specific behaviour (gate shapes, resampler, KV-cache growth, error messages) is in
test_prism_core.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import prism
from prism.bench.streaming import random_observation, streaming_cost
from prism.config import ConfigError, config_fields
from prism.nn.attention import Attention, AttentionGate
from prism.nn.gru_gate import GRUGate
from prism.nn.left_align import PaddingLayoutError
from prism.policies import BatchError

from _policy_helpers import random_batch, step_obs, stream

torch.set_num_threads(1)

ALL = prism.available_policies()
MEMORY = 4
SMALL = dict(d_model=32, n_heads=2, tokens_per_camera=3, feature_dim=8, state_dim=5, action_dim=3, chunk_size=4,
             text_dim=16, head_hidden=32)
# state ignores the memory budget (documented in each module): history since reset lives on
UNBOUNDED_MEMORY = {"lstm", "mamba", "linear"}
EXPECTED = {"prism", "full", "hybrid", "prism-nomem", "lstm", "mamba", "trxl", "gtrxl", "linear", "ptp", "prism-ptp",
            "smt", "sam2act", "prism-nogate", "prism-lineargate", "prism-blindgate", "prism-sink", "prism-tokendrop",
            "prism-m2", "prism-m9", "prism-m80", "prism-m200"}


def small(name: str, **kw) -> prism.Policy:
    over = dict(SMALL)
    fields = config_fields(prism.policy_spec(name).config_class)
    if name != "prism-nomem":
        over["memory_steps"] = MEMORY
    if "segment_steps" in fields:
        over["segment_steps"] = 3  # windows of 9 steps cross several segments
    if "ptp_hidden" in fields:
        over["ptp_hidden"] = 16
    over.update(kw)
    return prism.make_policy(name, **over).eval()


def batch_for(policy, steps: int = 6, batch_size: int = 2, seed: int = 0) -> dict:
    batch = random_batch(policy.config, batch_size=batch_size, steps=steps, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    for key, shape in getattr(policy, "extra_observation_shapes", dict)().items():
        batch[key] = torch.rand(batch_size, steps, *shape, generator=g)
    return batch


def test_registry_holds_every_baseline_and_ablation():
    assert EXPECTED <= set(ALL), sorted(EXPECTED - set(ALL))


# ------------------------------------------------------------------------- construction ---
@pytest.mark.parametrize("name", ALL)
def test_forward_backward_reaches_every_parameter(name):
    torch.manual_seed(0)
    p = small(name).train()
    loss, metrics = p(batch_for(p, steps=5))
    assert torch.isfinite(loss) and loss.dim() == 0
    assert {"loss", "bc_loss", "action_l1"} <= set(metrics)
    loss.backward()
    dead = [n for n, w in p.named_parameters() if w.requires_grad and (w.grad is None or not torch.isfinite(w.grad).all())]
    assert not dead, f"{name}: parameters without a finite gradient: {dead[:8]}"
    assert p.predict_action_chunk(batch_for(p, steps=5)).shape == (2, 5, SMALL["chunk_size"], SMALL["action_dim"])


@pytest.mark.parametrize("name", ALL)
def test_loss_decreases_on_a_tiny_fixed_dataset(name):
    torch.manual_seed(0)
    p = small(name).train()
    batch = batch_for(p, steps=5)
    opt = torch.optim.AdamW(p.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        loss, metrics = p(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(metrics["bc_loss"])
    assert losses[-1] < 0.7 * losses[0], (name, losses[0], losses[-1])


# ---------------------------------------------------------------- causality, streaming ---
@pytest.mark.parametrize("name", ALL)
def test_causal_and_reads_the_previous_action(name):
    torch.manual_seed(0)
    p = small(name)
    batch = batch_for(p, steps=6)
    ref = p.predict_action_chunk(batch)
    future = {k: v.clone() for k, v in batch.items()}
    future["observation.state"][:, 4:] += 5.0
    out = p.predict_action_chunk(future)
    assert torch.allclose(out[:, :4], ref[:, :4], atol=1e-5), "a later step changed an earlier output"
    assert not torch.allclose(out[:, 4], ref[:, 4], atol=1e-4)
    acted = {k: v.clone() for k, v in batch.items()}
    acted["action"][:, 2, 0] += 3.0  # the action executed at step 2 is an input of step 3
    out = p.predict_action_chunk(acted)
    assert torch.allclose(out[:, :3], ref[:, :3], atol=1e-5)
    assert not torch.allclose(out[:, 3], ref[:, 3], atol=1e-4)


@pytest.mark.parametrize("name", ALL)
def test_context_actions_are_history_but_not_targets(name):
    """``action_is_context`` (a driver's steps in a DAgger episode): their targets leave the loss, but the
    action executed there still reaches the next step, as in deployment (padding would hide it)."""
    torch.manual_seed(0)
    p = small(name)
    batch = batch_for(p, steps=6)
    batch["action_is_context"] = torch.zeros(batch["action"].shape[:3], dtype=torch.bool)
    batch["action_is_context"][:, :3] = True  # steps 0-2 were driven
    loss_a, _ = p(batch)
    changed = {k: v.clone() for k, v in batch.items()}
    changed["action"][:, :3, 1:] += 100.0  # targets of the driven steps only (not the executed actions)
    assert torch.allclose(p(changed)[0], loss_a)
    acted = {k: v.clone() for k, v in batch.items()}
    acted["action"][:, 2, 0] += 3.0  # the driver's executed action at step 2 is step 3's previous action
    assert not torch.allclose(p.predict_action_chunk(acted)[:, 3], p.predict_action_chunk(batch)[:, 3], atol=1e-4)
    assert not torch.allclose(p(acted)[0], loss_a)


@pytest.mark.parametrize("name", ALL)
def test_prev_action_drop_one_removes_the_action_input_in_training_and_streaming(name):
    torch.manual_seed(0)
    p = small(name, prev_action_drop=1.0)
    batch = batch_for(p, steps=6)
    acted = {k: v.clone() for k, v in batch.items()}
    acted["action"][:, :, 0] += 3.0  # every executed action changes; targets are not inputs
    assert torch.allclose(p.predict_action_chunk(acted), p.predict_action_chunk(batch), atol=1e-5)
    assert torch.allclose(stream(p, acted), stream(p, batch), atol=1e-5)


def test_prev_action_drop_masks_that_share_of_steps_while_training_only():
    torch.manual_seed(0)
    p = small("prism", prev_action_drop=0.5)
    valid = torch.ones(4000, dtype=torch.bool)
    assert torch.equal(p.eval()._drop_prev_actions(valid), valid)  # inference reads every action
    kept = p.train()._drop_prev_actions(valid).float().mean().item()
    assert 0.45 < kept < 0.55
    with pytest.raises(ConfigError, match="prev_action_drop"):
        prism.make_policy("prism", prev_action_drop=1.5)


@pytest.mark.parametrize("language", ["step", "prefix"])
@pytest.mark.parametrize("name", ALL)
def test_streaming_equals_batch_within_and_beyond_memory(name, language):
    """9 steps with n=4: t <= n and the rolling window / recurrence beyond it."""
    torch.manual_seed(0)
    p = small(name, language=language)
    batch = batch_for(p, steps=9)
    assert torch.allclose(stream(p, batch), p.predict_action_chunk(batch), atol=1e-5)


@pytest.mark.parametrize("name", ALL)
def test_the_evaluator_streams_each_environment_alone(name):
    """Beside another environment (which finishes early) an environment gets exactly the actions it
    gets alone: the evaluator's agent gives each its own streaming copy of the policy."""
    from prism.evaluation.agents import PolicyAgent

    p = small(name)
    batch = batch_for(p, steps=6)
    keys = [k for k in batch if k.startswith("observation.")] + ["task"]
    envs = [[{k: batch[k][i] if k == "task" else batch[k][i, t] for k in keys} for t in range(6)] for i in range(2)]
    agent = PolicyAgent(p, lambda obs: {k: torch.stack([o[k] for o in obs]) for k in keys}, memory_stride=1)
    agent.reset(2)
    together = [agent.act([envs[0][t] if t < 3 else None, envs[1][t]], [{}, {}]) for t in range(6)]
    agent.reset(1)
    alone = [agent.act([envs[1][t]], [{}]) for t in range(6)]
    assert np.array_equal(np.stack([a[1] for a in together]), np.stack([a[0] for a in alone]))
    assert not np.array_equal(together[0][0], together[0][1])  # the two environments differ


@pytest.mark.parametrize("name", ALL)
def test_start_padding_is_invisible(name):
    """A window padded at the start gives the outputs of the unpadded window (= streaming from its first step)."""
    torch.manual_seed(0)
    p = small(name)
    batch = batch_for(p, steps=5)
    ref = p.predict_action_chunk(batch)
    pads = [3, 1]
    t = 5 + max(pads)
    padded = {"task": batch["task"]}
    for k, v in batch.items():
        if k == "task":
            continue
        out = torch.randn(2, t, *v.shape[2:]) if torch.is_floating_point(v) else torch.zeros(2, t, *v.shape[2:])
        for row, pad in enumerate(pads):
            out[row, pad:pad + 5] = v[row]
        padded[k] = out
    is_pad = torch.ones(2, t, dtype=torch.bool)
    for row, pad in enumerate(pads):
        is_pad[row, pad:pad + 5] = False
    padded["observation.state_is_pad"] = is_pad
    padded["observation.timestep"] = torch.stack([torch.arange(t) - pad for pad in pads])
    out = p.predict_action_chunk(padded)
    for row, pad in enumerate(pads):
        assert torch.allclose(out[row, pad:pad + 5], ref[row], atol=1e-5), (name, row)


@pytest.mark.parametrize("name", ALL)
def test_streaming_state_stops_growing_past_the_budget(name):
    """Rolling caches stop at n steps, segment memories at n..n+S, recurrent states never grow."""
    p = small(name)
    sizes = {}
    for steps in (12, 24):  # both past the budget, same Transformer-XL segment phase
        sizes[steps] = streaming_cost(p, steps - 1, timed_steps=1)["state_bytes"]
    assert sizes[12] > 0 or p.config.memory_steps == 1  # n = 1 keeps nothing between steps
    assert sizes[24] == sizes[12], f"{name}: streaming state grew from {sizes[12]} to {sizes[24]} bytes"


@pytest.mark.parametrize("name", sorted(UNBOUNDED_MEMORY))
def test_recurrent_state_carries_history_beyond_the_budget(name):
    """The documented choice: recurrent / linear-attention state ignores n, so step 0 still matters at step 8."""
    torch.manual_seed(0)
    p = small(name, memory_steps=2)
    batch = batch_for(p, steps=9)
    ref = p.predict_action_chunk(batch)
    changed = {k: v.clone() for k, v in batch.items()}
    changed["observation.state"][:, 0] += 5.0
    assert not torch.allclose(p.predict_action_chunk(changed)[:, 8], ref[:, 8], atol=1e-6)


@pytest.mark.parametrize("name", ["lstm", "mamba", "trxl", "gtrxl"])
def test_padding_between_valid_steps_is_rejected_by_recurrent_backbones(name):
    p = small(name)
    batch = batch_for(p, steps=5)
    batch["observation.state_is_pad"] = torch.tensor([[False, True, False, False, False]] * 2)
    with pytest.raises(PaddingLayoutError, match="between valid steps"):
        p.predict_action_chunk(batch)


# ----------------------------------------------------------------------------- save/load ---
@pytest.mark.parametrize("name", ALL)
def test_save_load_round_trip(tmp_path, name):
    torch.manual_seed(0)
    p = small(name)
    p.set_normalization({"action": {"mean": torch.ones(3), "std": torch.full((3,), 2.0)}})
    batch = batch_for(p, steps=4)
    folder = p.save_pretrained(tmp_path / name)
    assert sorted(f.name for f in folder.iterdir()) == ["config.json", "model.safetensors"]
    assert json.loads((folder / "config.json").read_text())["policy"] == name
    q = prism.load_policy(folder).eval()
    assert q.name == name and type(q) is type(p) and q.config == p.config
    assert torch.equal(q.predict_action_chunk(batch), p.predict_action_chunk(batch))
    assert torch.allclose(stream(q, batch), p.predict_action_chunk(batch), atol=1e-5)


def test_normalize_language_standardises_the_instruction_and_is_saved(tmp_path):
    torch.manual_seed(0)
    p = small("prism", normalize_language=True).eval()
    text_dim = p.config.text_dim
    batch = batch_for(p, steps=3)
    with pytest.raises(BatchError, match="'task' entry"):
        p.set_normalization({"action": {"mean": torch.zeros(3), "std": torch.ones(3)}})
    mean, std = torch.randn(text_dim), torch.rand(text_dim) + 0.01
    p.set_normalization({"task": {"mean": mean, "std": std}})
    standardised = (batch["task"] - mean) / std
    assert torch.allclose(p._text(batch["task"], 2), standardised)
    # the same as a policy without the switch fed the standardised embedding itself
    plain = small("prism").eval()
    plain.load_state_dict({k: v for k, v in p.state_dict().items() if not k.startswith("normalizer.task")})
    assert torch.allclose(p.predict_action_chunk(batch), plain.predict_action_chunk({**batch, "task": standardised}))
    q = prism.load_policy(p.save_pretrained(tmp_path / "p")).eval()
    assert torch.equal(q.normalizer.task_std, p.normalizer.task_std)
    assert torch.equal(q.predict_action_chunk(batch), p.predict_action_chunk(batch))
    # off by default, and ignored task stats leave the embedding alone
    plain.set_normalization({"task": {"mean": mean, "std": std}})
    assert torch.equal(plain._text(batch["task"], 2), batch["task"])


# ------------------------------------------------------------------------------- fairness ---
def test_parameter_counts_within_ten_percent_of_prism_at_default_size():
    ref = prism.make_policy("prism").num_parameters()
    counts = {name: prism.make_policy(name).num_parameters() for name in ALL}
    off = {n: round(c / ref, 3) for n, c in counts.items() if abs(c / ref - 1) > 0.10}
    assert not off, f"parameter count / prism's ({ref:,d}) outside 0.9..1.1: {off}"


def test_streaming_cost_runs_the_steps_it_claims():
    p = small("lstm")
    r = streaming_cost(p, 5, timed_steps=2)
    assert p._t == 7 and r["filled_steps"] == 5 and r["timed_steps"] == 2
    assert r["seconds_per_step"] > 0 and r["state_bytes"] == p.memory_bytes > 0
    obs = random_observation(small("sam2act"), batch_size=3)
    assert obs["observation.object_coords"].shape == (3, 4, 2)
    with pytest.raises(ValueError, match="timed_steps"):
        streaming_cost(p, 5, timed_steps=0)


# ------------------------------------------------------------------------------ bad input ---
def test_unknown_names_list_the_available_ones():
    with pytest.raises(KeyError, match="available: .*gtrxl.*lstm.*sam2act"):
        prism.make_policy("bc-transformer")


@pytest.mark.parametrize("name,override,match", [
    ("lstm", dict(compression=2.0), "compression"),
    ("mamba", dict(lstm_hidden=64), "lstm_hidden"),
    ("linear", dict(segment_steps=4), "segment_steps"),
    ("trxl", dict(num_objects=3), "num_objects"),
    ("smt", dict(ptp_weight=1.0), "ptp_weight"),
    ("prism", dict(ptp_weight=1.0), "ptp_weight"),
])
def test_overrides_that_do_not_apply_are_rejected_by_name(name, override, match):
    with pytest.raises(ConfigError, match=match):
        prism.make_policy(name, **override)


@pytest.mark.parametrize("name,override,match", [
    ("linear", dict(gate="sink"), "sink.*linear"),
    ("linear", dict(attn_logit_scale=2.0), "attn_logit_scale"),
    ("trxl", dict(gate="sink"), "sink"),
    ("lstm", dict(n_layers=1), "local_layers"),
    ("smt", dict(n_layers=2), "decoder layer"),
    ("lstm", dict(lstm_hidden=0), "lstm_hidden"),
    ("ptp", dict(ptp_weight=-1.0), "ptp_weight"),
    ("sam2act", dict(num_objects=0), "num_objects"),
])
def test_invalid_baseline_configs_name_the_field(name, override, match):
    with pytest.raises(ConfigError, match=match):
        prism.make_policy(name, **override)


def test_sam2act_requires_the_coordinates_key_in_batches_and_streaming():
    p = small("sam2act")
    batch = batch_for(p, steps=3)
    del batch["observation.object_coords"]
    with pytest.raises(BatchError, match=r"observation\.object_coords.*\(2, 3, 4, 2\)"):
        p.predict_action_chunk(batch)
    p.reset(2)
    with pytest.raises(BatchError, match=r"observation\.object_coords.*\(2, 4, 2\)"):
        p.select_action(step_obs(batch, 0))
    batch["observation.object_coords"] = torch.rand(2, 3, 5, 2)
    with pytest.raises(BatchError, match=r"\(2, 3, 5, 2\).*\(2, 3, 4, 2\)"):
        p.predict_action_chunk(batch)


# ------------------------------------------------------------------ ablation switches ---
def _attention_layers(p):
    return [m for m in p.modules() if isinstance(m, Attention) and m is not getattr(p, "resampler", None)
            and not any(m is r.cross for r in p.modules() if hasattr(r, "queries"))]


def test_gate_ablations_change_the_gate_they_name():
    gates = lambda p: [m for m in p.modules() if isinstance(m, AttentionGate)]  # noqa: E731
    n_attn = len(_attention_layers(small("prism")))
    assert n_attn == 4  # local + 2 global + fusion; the resampler's cross-attention is never gated
    assert gates(small("prism-nogate")) == []
    blind = gates(small("prism-blindgate"))
    assert len(blind) == n_attn and all(sum(w.numel() for w in g.parameters()) == 1 for g in blind)
    linear = gates(small("prism-lineargate"))
    assert len(linear) == n_attn and all(isinstance(g.net, torch.nn.Linear) for g in linear)
    mlp = gates(small("prism"))
    assert all(isinstance(g.net, torch.nn.Sequential) for g in mlp)
    sink = small("prism-sink")
    assert gates(sink) == [] and all(a.sink_key is not None for a in _attention_layers(sink))
    # the sink's key is in the computation: moving it changes the output
    batch = batch_for(sink, steps=3)
    ref = sink.predict_action_chunk(batch)
    with torch.no_grad():
        for a in _attention_layers(sink):
            a.sink_key.fill_(3.0)
    assert not torch.allclose(sink.predict_action_chunk(batch), ref, atol=1e-4)


def test_gateless_ablations_keep_prisms_size():
    ref = prism.make_policy("prism").num_parameters()
    for name in ("prism-nogate", "prism-blindgate", "prism-sink"):
        assert abs(prism.make_policy(name).num_parameters() / ref - 1) < 0.01, name


def test_token_drop_acts_in_training_only():
    torch.manual_seed(0)
    drop = small("prism-tokendrop")
    assert all(a.token_drop == 0.1 for a in _attention_layers(drop))
    plain = small("prism")
    plain.load_state_dict(drop.state_dict())
    batch = batch_for(drop, steps=5)
    assert torch.equal(drop.predict_action_chunk(batch), plain.predict_action_chunk(batch))
    drop.train()
    a, _ = drop(batch)
    b, _ = drop(batch)
    assert not torch.allclose(a, b), "token drop should make training forwards stochastic"


def test_logit_scale_override_scales_every_attention():
    torch.manual_seed(0)
    base, hot = small("prism"), small("prism", attn_logit_scale=4.0)
    hot.load_state_dict(base.state_dict())
    for a, b in zip(_attention_layers(base), _attention_layers(hot)):
        assert b.scale == pytest.approx(4.0 * a.scale)
    batch = batch_for(base, steps=4)
    assert not torch.allclose(hot.predict_action_chunk(batch), base.predict_action_chunk(batch), atol=1e-4)


@pytest.mark.parametrize("name,kept_default,kept_paper", [
    ("prism-m2", 17, 199), ("prism-m9", 4, 44), ("prism-m80", 2, 5), ("prism-m200", 2, 2)])
def test_compression_ablations_set_the_tokens_kept_per_step(name, kept_default, kept_paper):
    assert prism.make_config(name).compressed_tokens == kept_default  # k_tot = 34
    paper = prism.make_config(name, tokens_per_camera=198)  # k_tot = 398: m reaches its name
    assert paper.compressed_tokens == kept_paper
    assert paper.compression_factor == pytest.approx(float(name.split("-m")[1]), rel=0.12)
    p = small(name, tokens_per_camera=8)  # k_tot = 18 in the streaming cache
    p.reset(1)
    p.select_action(random_observation(p))
    assert p.cached_tokens() == p.config.compressed_tokens


@pytest.mark.parametrize("n", [1, 2, 5])
def test_memory_override_bounds_what_streaming_keeps(n):
    p = small("prism", memory_steps=n)
    p.reset(1)
    for _ in range(8):
        p.select_action(random_observation(p))
    assert p.cached_tokens() == p.config.compressed_tokens * max(n - 1, 0)


# ------------------------------------------------------------------- baseline switches ---
def test_gtrxl_gates_start_near_identity_and_trxl_has_none():
    assert not any(isinstance(m, GRUGate) for m in small("trxl").modules())
    g = small("gtrxl")
    gates = [m for m in g.modules() if isinstance(m, GRUGate)]
    assert len(gates) == 2 * g.config.memory_layers
    x, y = torch.randn(4, 7, 32), torch.randn(4, 7, 32)
    for gate in gates:
        gate.requires_grad_(False)
        assert float(gate.update_gate(x, y).mean()) < 0.2  # b_g = 2: mostly pass the stream through
        assert (gate(x, y) - x).abs().mean() < 0.5 * x.abs().mean()


def test_trxl_memory_is_the_last_n_steps_per_segment():
    p = small("trxl", memory_steps=4, segment_steps=3)
    p.reset(1)
    seen = []
    for _ in range(9):
        p.select_action(random_observation(p))
        seen.append(p._memory.num_steps)
    # within a segment the cache grows by one step; at each segment end it is cut to n = 4
    assert seen == [1, 2, 3, 4, 5, 4, 5, 6, 4]


def test_ptp_predicts_the_actions_before_the_previous_one():
    torch.manual_seed(0)
    p = small("ptp", ptp_steps=2)
    batch = batch_for(p, steps=5)
    targets, valid = p.past_targets(batch, torch.ones(2, 5, dtype=torch.bool))
    executed = batch["action"][:, :, 0]
    assert torch.equal(targets[:, 4, 0], executed[:, 2]) and torch.equal(targets[:, 4, 1], executed[:, 1])
    assert valid[:, :2].sum() == 0 and bool(valid[:, 2, 0].all()) and not bool(valid[:, 2, 1].any())
    loss, metrics = p.train()(batch)
    assert metrics["loss"] == pytest.approx(metrics["bc_loss"] + metrics["ptp_loss"], rel=1e-5)
    batch["action"][:, 0, 0] += 10.0  # a past action only the PTP loss looks at, at steps 2 (and 3)
    assert p(batch)[1]["ptp_loss"] != pytest.approx(metrics["ptp_loss"])
    off = small("ptp", ptp_weight=0.0).train()
    _, m = off(batch)
    assert "ptp_loss" not in m and m["loss"] == pytest.approx(m["bc_loss"])


def test_ptp_is_on_the_flat_transformer_and_prism_ptp_on_prism():
    assert prism.make_config("ptp").backbone == "full" and prism.make_config("prism-ptp").backbone == "prism"
    full, ptp = small("full"), small("ptp")
    missing, unexpected = ptp.load_state_dict(full.state_dict(), strict=False)
    assert all(k.startswith("past_head") for k in missing) and not unexpected
    batch = batch_for(full, steps=4)
    assert torch.equal(ptp.predict_action_chunk(batch), full.predict_action_chunk(batch))  # training-only switch


def test_sam2act_memory_holds_past_coordinates_within_the_budget():
    torch.manual_seed(0)
    p = small("sam2act", memory_steps=3)
    batch = batch_for(p, steps=7)
    ref = p.predict_action_chunk(batch)
    recent = {k: v.clone() for k, v in batch.items()}
    recent["observation.object_coords"][:, 4] = torch.rand(2, 4, 2)
    out = p.predict_action_chunk(recent)
    assert torch.allclose(out[:, :4], ref[:, :4], atol=1e-6)
    assert not torch.allclose(out[:, 6], ref[:, 6], atol=1e-5)  # step 4 is in step 6's memory
    old = {k: v.clone() for k, v in batch.items()}
    old["observation.object_coords"][:, 3] = torch.rand(2, 4, 2)
    # coordinates enter only the memory bank and step 3's own stream: step 4 remembers them,
    # step 6 (memory: steps 4..6) no longer can
    out = p.predict_action_chunk(old)
    assert not torch.allclose(out[:, 4], ref[:, 4], atol=1e-5)
    assert torch.allclose(out[:, 6], ref[:, 6], atol=1e-6)
    missing = {k: v.clone() for k, v in batch.items()}
    missing["observation.object_coords_is_pad"] = torch.zeros(2, 7, 4, dtype=torch.bool)
    missing["observation.object_coords_is_pad"][:, :, 1] = True
    a = p.predict_action_chunk(missing)
    missing["observation.object_coords"][:, :, 1] = torch.rand(2, 7, 2)
    assert torch.allclose(p.predict_action_chunk(missing), a, atol=1e-6)  # undetected objects are ignored


def test_smt_memory_is_one_entry_per_step_within_the_budget():
    p = small("smt", memory_steps=3)
    p.reset(1)
    for _ in range(6):
        p.select_action(random_observation(p))
    caches = p._memory["decoder"]
    assert len(caches) == p.config.decoder_layers and all(c.num_tokens == 2 for c in caches)  # n - 1 kept
    assert p._memory["encoder"].num_tokens == 2
