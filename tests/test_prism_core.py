"""PRISM core: gating, resampler, causality, memory budget, streaming, KV cache, save/load, errors."""

from __future__ import annotations

import pytest
import torch

import prism
from prism.config import ConfigError
from prism.nn.attention import Attention, AttentionGate
from prism.nn.heads import ActionChunkHead, bc_loss
from prism.nn.resampler import Resampler
from prism.policies import BatchError

from _policy_helpers import random_batch, step_obs, stream

CORE = ["prism", "full", "hybrid", "prism-nomem"]
SMALL = dict(d_model=32, n_heads=2, n_layers=4, tokens_per_camera=3, feature_dim=8, state_dim=5,
             action_dim=3, chunk_size=4, text_dim=16, head_hidden=32)


def small(name: str, **kw):
    over = dict(SMALL)
    if name != "prism-nomem":
        over["memory_steps"] = 4
    over.update(kw)
    p = prism.make_policy(name, **over)
    return p.eval()


# ------------------------------------------------------------------------------ gating ---
def test_zero_gate_removes_attention_contribution():
    torch.manual_seed(0)
    attn = Attention(16, 2, gate="mlp")
    x = torch.randn(2, 5, 16)
    assert attn(x).abs().max() > 1e-3
    with torch.no_grad():
        attn.gate.net[-1].weight.zero_()
        attn.gate.net[-1].bias.fill_(-1e4)  # sigmoid(-1e4) == 0
    assert attn(x).abs().max() == 0


@pytest.mark.parametrize("kind,width", [("mlp", 16), ("linear", 16), ("blind", 1)])
def test_gate_shapes(kind, width):
    g = AttentionGate(16, kind)
    out = g(torch.randn(3, 7, 16))
    assert out.shape == (3, 7, width)
    assert bool(((out > 0) & (out < 1)).all())


def test_blind_gate_has_one_parameter_per_layer_and_feature_gate_is_mlp():
    blind = small("prism", gate="blind")
    gates = [m for m in blind.modules() if isinstance(m, AttentionGate)]
    assert len(gates) == SMALL["n_layers"]
    assert all(sum(p.numel() for p in g.parameters()) == 1 for g in gates)
    paper = small("prism", gate="mlp")
    g = next(m for m in paper.modules() if isinstance(m, AttentionGate))
    assert len([m for m in g.net if isinstance(m, torch.nn.Linear)]) == 2
    assert sum(1 for m in small("prism", gate="none").modules() if isinstance(m, AttentionGate)) == 0


# --------------------------------------------------------------------------- resampler ---
@pytest.mark.parametrize("queries", [1, 3, 8])
def test_resampler_outputs_configured_summary_tokens(queries):
    r = Resampler(32, 2, queries)
    assert r(torch.randn(4, 11, 32)).shape == (4, queries, 32)


def test_compression_factor_sets_summary_tokens():
    paper = dict(tokens_per_camera=198, feature_dim=8, d_model=32, n_heads=2)
    for m, summaries in [(2, 198), (9, 43), (80, 4), (200, 1)]:
        cfg = prism.make_config("prism", compression=m, **paper)
        assert cfg.tokens_per_step == 398
        assert cfg.summary_tokens == summaries
        assert abs(cfg.compression_factor - m) / m < 0.1 or m == 200
    p = small("prism", summary_tokens=3)
    assert p.resampler.num_queries == 3 and p.config.compressed_tokens == 4


# --------------------------------------------------------------------------- causality ---
@pytest.mark.parametrize("name", CORE)
def test_future_steps_do_not_change_past_outputs(name):
    torch.manual_seed(0)
    p = small(name)
    batch = random_batch(p.config, steps=6)
    base = p.predict_action_chunk(batch)
    cut = 3
    perturbed = {k: v.clone() if torch.is_tensor(v) else v for k, v in batch.items()}
    for k, v in perturbed.items():
        if k.startswith("observation.") or k == "action":
            v[:, cut + 1:] += torch.randn_like(v[:, cut + 1:])
    out = p.predict_action_chunk(perturbed)
    assert torch.allclose(out[:, :cut + 1], base[:, :cut + 1], atol=1e-5)
    assert not torch.allclose(out[:, cut + 1:], base[:, cut + 1:], atol=1e-3)


def test_memory_budget_limits_what_a_step_sees():
    """With n=2, step t must not depend on the observation at t-2 in any way in a 1-layer stack."""
    torch.manual_seed(0)
    p = small("full", memory_steps=2, n_layers=1)
    batch = random_batch(p.config, steps=5)
    base = p.predict_action_chunk(batch)
    pert = {k: v.clone() if torch.is_tensor(v) else v for k, v in batch.items()}
    pert["observation.state"][:, 1] += 5.0
    out = p.predict_action_chunk(pert)
    assert torch.allclose(out[:, 3:], base[:, 3:], atol=1e-5)   # steps 3, 4 are >= 2 steps later
    assert not torch.allclose(out[:, 2], base[:, 2], atol=1e-3)  # step 2 still sees step 1


def test_nomem_sees_only_the_current_step_and_previous_action():
    torch.manual_seed(0)
    p = small("prism-nomem")
    batch = random_batch(p.config, steps=5)
    base = p.predict_action_chunk(batch)
    pert = {k: v.clone() if torch.is_tensor(v) else v for k, v in batch.items()}
    for cam in p.config.cameras:
        pert[f"observation.features.{cam}"][:, 2] += 3.0
    pert["observation.state"][:, 2] += 3.0
    out = p.predict_action_chunk(pert)
    assert torch.allclose(out[:, 3:], base[:, 3:], atol=1e-5)
    assert not torch.allclose(out[:, 2], base[:, 2], atol=1e-3)


def test_memoryless_policy_has_no_clock():
    """Same observation at step 1 and step 7: a memoryless policy must answer the same (no absolute time)."""
    torch.manual_seed(0)
    p = small("prism-nomem")
    batch = random_batch(p.config, steps=8)
    for k, v in batch.items():
        if k != "task":
            v[:, 7] = v[:, 1]
    batch["action"][:, 6] = batch["action"][:, 0]  # same previous action too
    out = p.predict_action_chunk(batch)
    assert torch.allclose(out[:, 7], out[:, 1], atol=1e-5)
    # the paper's static prefix under RoPE would leak the step index
    q = small("prism-nomem", language="prefix")
    out = q.predict_action_chunk(batch)
    assert not torch.allclose(out[:, 7], out[:, 1], atol=1e-4)


def test_start_padding_is_invisible():
    """A window padded at the start gives the same outputs as the unpadded window."""
    torch.manual_seed(0)
    p = small("prism", memory_steps=8)
    batch = random_batch(p.config, steps=5)
    ref = p.predict_action_chunk(batch)
    pad = 3
    padded = {}
    for k, v in batch.items():
        if k == "task":
            padded[k] = v
        else:
            padded[k] = torch.cat([torch.randn(v.shape[0], pad, *v.shape[2:]), v], dim=1)
    padded["observation.state_is_pad"] = torch.tensor([[True] * pad + [False] * 5] * 2)
    padded["observation.timestep"] = torch.arange(-pad, 5).expand(2, -1)
    out = p.predict_action_chunk(padded)
    assert torch.allclose(out[:, pad:], ref, atol=1e-5)


@pytest.mark.parametrize("gate", ["mlp", "linear", "blind", "none", "sink"])
def test_last_token_block_equals_full_block_row(gate):
    """PRISM's last fusion block computes only the token the head reads; it must equal that row."""
    from prism.nn.blocks import Block

    torch.manual_seed(0)
    blk = Block(16, 2, gate=gate)
    x = torch.randn(3, 7, 16)
    assert torch.allclose(blk.forward_last(x), blk(x)[:, -1:], atol=1e-6)


@pytest.mark.parametrize("name", CORE)
def test_materialising_attention_matches_fused_sdpa(name):
    """The benchmark's "math" kernel computes the same attention as fused SDPA, padding included."""
    from prism.nn.attention import attention_impl

    torch.manual_seed(0)
    p = small(name, gate="sink")
    batch = random_batch(p.config, steps=6)
    batch["observation.state_is_pad"] = torch.tensor([[True, True, False, False, False, False]] * 2)
    ref = p.predict_action_chunk(batch)
    with attention_impl("math"):
        out = p.predict_action_chunk(batch)
        streamed = stream(p, {k: (v if k == "task" else v[:, 2:]) for k, v in batch.items()})
    assert torch.allclose(out[:, 2:], ref[:, 2:], atol=1e-5)
    assert torch.allclose(streamed, ref[:, 2:], atol=1e-5)
    with pytest.raises(ValueError, match="sdpa"):
        attention_impl("flash3")


# --------------------------------------------------------------------------- streaming ---
@pytest.mark.parametrize("name", CORE)
@pytest.mark.parametrize("gate,language", [("mlp", "step"), ("sink", "step"), ("mlp", "prefix")])
def test_streaming_equals_batch_within_and_beyond_memory(name, gate, language):
    torch.manual_seed(0)
    p = small(name, gate=gate, language=language)
    batch = random_batch(p.config, steps=9)  # n = 4 (1 for nomem): covers t <= n and the rolling window
    assert torch.allclose(stream(p, batch), p.predict_action_chunk(batch), atol=1e-5)


def test_streaming_with_string_instructions():
    p = small("prism")
    batch = random_batch(p.config, steps=3)
    batch["task"] = ["put the lemon in the sink", "turn the stove off"]
    assert torch.allclose(stream(p, batch), p.predict_action_chunk(batch), atol=1e-5)


def test_kv_cache_holds_compressed_tokens_for_prism_and_all_tokens_for_full():
    torch.manual_seed(0)
    pr, fu = small("prism", summary_tokens=2), small("full")
    batch = random_batch(pr.config, steps=7)
    n, k = pr.config.memory_steps, pr.config.tokens_per_step
    c = pr.config.compressed_tokens
    for p, per_step in ((pr, c), (fu, k)):
        p.reset(2)
        sizes = []
        for t in range(7):
            p.select_action(step_obs(batch, t))
            sizes.append(p.cached_tokens())
        prefix = 0  # language="step": the instruction rides on each step's proprio token
        # after step t the cache holds min(t+1, n-1) steps the next query can still see, plus the prefix
        expected = [prefix + per_step * min(t + 1, n - 1) for t in range(7)]
        assert sizes == expected, (p.name, sizes, expected)
        growth = sizes[1] - sizes[0]
        assert growth == per_step
    assert pr.memory_bytes * (k / c) == pytest.approx(fu.memory_bytes * (pr.config.global_layers / 4), rel=0.3)


def test_select_action_requires_reset():
    p = small("prism")
    with pytest.raises(RuntimeError, match="reset"):
        p.select_action(step_obs(random_batch(p.config, steps=1), 0))


# --------------------------------------------------------------------------- save/load ---
@pytest.mark.parametrize("name", CORE)
def test_save_load_round_trip(tmp_path, name):
    torch.manual_seed(0)
    p = small(name)
    p.set_normalization({"action": {"mean": torch.ones(3), "std": torch.full((3,), 2.0)}})
    batch = random_batch(p.config, steps=4)
    folder = p.save_pretrained(tmp_path / name)
    assert sorted(f.name for f in folder.iterdir()) == ["config.json", "model.safetensors"]
    q = prism.load_policy(folder).eval()
    assert q.name == name and q.config == p.config
    assert torch.equal(q.predict_action_chunk(batch), p.predict_action_chunk(batch))


def test_load_rejects_corrupt_checkpoint(tmp_path):
    p = small("prism")
    folder = p.save_pretrained(tmp_path / "ckpt")
    (folder / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        prism.load_policy(folder)
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        prism.load_policy(tmp_path / "missing")


# --------------------------------------------------------------------------- training ----
def test_forward_trains_every_step_and_loss_decreases():
    torch.manual_seed(0)
    p = small("prism").train()
    batch = random_batch(p.config, steps=5)
    opt = torch.optim.AdamW(p.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss, metrics = p(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(metrics["loss"])
    assert losses[-1] < 0.6 * losses[0]
    assert set(metrics) >= {"loss", "bc_loss", "action_l1"}


def test_padded_targets_do_not_contribute_to_loss():
    torch.manual_seed(0)
    p = small("prism")
    batch = random_batch(p.config, steps=4)
    batch["action_is_pad"] = torch.zeros(2, 4, 4, dtype=torch.bool)
    batch["action_is_pad"][:, :, 2:] = True
    loss_a, _ = p(batch)
    batch["action"][:, :, 2:] += 100.0  # only padded entries change
    loss_b, _ = p(batch)
    assert torch.allclose(loss_a, loss_b)


@pytest.mark.parametrize("loss", ["l1", "l2", "gaussian", "gmm", "wta"])
def test_losses_are_finite_and_differentiable(loss):
    p = small("prism", loss=loss).train()
    value, _ = p(random_batch(p.config, steps=3))
    value.backward()
    assert torch.isfinite(value)
    assert p.head.net[-1].weight.grad is not None


def _fit_head(loss: str, targets: torch.Tensor, steps: int = 300) -> torch.Tensor:
    torch.manual_seed(0)
    head = ActionChunkHead(8, 32, chunk_size=2, action_dim=1, loss=loss, components=3)
    x = torch.ones(len(targets), 8)  # one input, two answers: the demonstrations split
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    valid = torch.ones(len(targets), 2, dtype=torch.bool)
    for _ in range(steps):
        pred, extra = head(x)
        loss_value = bc_loss(loss, pred, extra, targets, valid)
        opt.zero_grad()
        loss_value.backward()
        opt.step()
    return head(x[:1])[0].detach()


@pytest.mark.parametrize("loss", ["gmm", "wta"])
def test_mode_heads_commit_to_one_mode_where_regression_averages_them(loss):
    targets = torch.tensor([1.0, -1.0]).repeat(8)[:, None, None].expand(16, 2, 1).clone()
    averaged = _fit_head("l2", targets)
    committed = _fit_head(loss, targets)
    assert averaged.abs().max() < 0.1
    assert ((committed - 1).abs().max() < 0.1) or ((committed + 1).abs().max() < 0.1), committed


@pytest.mark.parametrize("loss", ["gmm", "wta"])
def test_mode_head_losses_ignore_padded_entries_and_stream_like_the_batch(loss):
    torch.manual_seed(0)
    p = small("prism", loss=loss, head_components=3)
    batch = random_batch(p.config, steps=5)
    assert torch.allclose(stream(p, batch), p.predict_action_chunk(batch), atol=1e-5)
    batch["action_is_pad"] = torch.zeros(batch["action"].shape[:3], dtype=torch.bool)
    batch["action_is_pad"][:, :, 2:] = True
    loss_a, _ = p(batch)
    batch["action"][:, :, 2:] += 100.0
    loss_b, _ = p(batch)
    assert torch.allclose(loss_a, loss_b)
    with pytest.raises(ConfigError, match="head_components"):
        prism.make_policy("prism", loss=loss, head_components=0)


# --------------------------------------------------------------------------- bad input ---
def test_errors_name_the_key_and_shapes():
    p = small("prism")
    batch = random_batch(p.config, steps=3)
    bad = dict(batch, **{"observation.state": torch.randn(2, 3, 7)})
    with pytest.raises(BatchError, match=r"observation\.state.*\(2, 3, 7\).*\(2, 3, 5\)"):
        p.predict_action_chunk(bad)
    cam = p.config.cameras[0]
    missing = {k: v for k, v in batch.items() if k != f"observation.features.{cam}"}
    with pytest.raises(BatchError, match=f"observation.features.{cam}"):
        p.predict_action_chunk(missing)
    renamed = dict(missing, **{"observation.features.frontview": batch[f"observation.features.{cam}"]})
    with pytest.raises(BatchError, match="frontview"):
        p.predict_action_chunk(renamed)
    nan = dict(batch, **{"observation.state": batch["observation.state"].clone()})
    nan["observation.state"][0, 1, 2] = float("nan")
    with pytest.raises(BatchError, match="observation.state.*NaN"):
        p.predict_action_chunk(nan)
    with pytest.raises(BatchError, match="'action'"):
        p({k: v for k, v in batch.items() if k != "action"})
    with pytest.raises(BatchError, match="task"):
        p.predict_action_chunk({k: v for k, v in batch.items() if k != "task"})
    pixels = {k: v for k, v in batch.items() if "features" not in k}
    pixels[f"observation.images.{cam}"] = torch.zeros(2, 3, 3, 8, 8, dtype=torch.uint8)
    with pytest.raises(BatchError, match="vision_encoder"):
        p.predict_action_chunk(pixels)


def test_streaming_errors_name_the_key():
    p = small("prism")
    p.reset(2)
    obs = step_obs(random_batch(p.config, steps=1), 0)
    obs["observation.state"] = torch.randn(2, 9)
    with pytest.raises(BatchError, match=r"observation\.state.*\(2, 9\).*\(2, 5\)"):
        p.select_action(obs)


@pytest.mark.parametrize("override,match", [
    (dict(d_model=30, n_heads=4), "divisible"),
    (dict(gate="sigmoid"), "gate must be one of"),
    (dict(memory_steps=0), "memory_steps"),
    (dict(backbone="rnn"), "backbone"),
    (dict(local_layers=2, fusion_layers=2, n_layers=4), "global layer"),
    (dict(loss="huber"), "loss"),
])
def test_invalid_configs_fail_where_built(override, match):
    with pytest.raises(ConfigError, match=match):
        prism.make_policy("prism", **override)


def test_unknown_policy_and_override_are_named():
    with pytest.raises(KeyError, match="available: .*prism"):
        prism.make_policy("transformer-xxl")
    with pytest.raises(ConfigError, match="not_a_field"):
        prism.make_policy("prism", not_a_field=3)


@pytest.mark.parametrize("chunk", [64, 3])  # one chunk; several, with a ragged last one
def test_checkpointed_local_stage_gives_the_same_loss_and_gradients(chunk):
    torch.manual_seed(0)
    a = small("prism").train()
    b = small("prism", checkpoint_local=True, checkpoint_steps=chunk).train()
    b.load_state_dict(a.state_dict())
    batch = random_batch(a.config, steps=4)
    la, _ = a(batch)
    lb, _ = b(batch)
    la.backward()
    lb.backward()
    assert torch.allclose(la, lb, atol=1e-6)
    for (n, pa), pb in zip(a.named_parameters(), b.parameters()):
        assert torch.allclose(pa.grad, pb.grad, atol=1e-5), n
