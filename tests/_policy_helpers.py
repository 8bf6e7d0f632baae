"""Random batches and streaming roll-outs shaped for any policy config."""

from __future__ import annotations

import torch


def random_batch(cfg, batch_size: int = 2, steps: int = 6, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    b = {
        "observation.state": torch.randn(batch_size, steps, cfg.state_dim, generator=g),
        "action": torch.randn(batch_size, steps, cfg.chunk_size, cfg.action_dim, generator=g),
        "task": torch.randn(batch_size, cfg.text_dim, generator=g),
    }
    for cam in cfg.cameras:
        b[f"observation.features.{cam}"] = torch.randn(batch_size, steps, cfg.tokens_per_camera, cfg.feature_dim,
                                                       generator=g)
    return b


def step_obs(batch: dict, t: int) -> dict:
    """The streaming observation at step t of a batch, with the action executed at t-1."""
    obs = {k: v[:, t] for k, v in batch.items() if k.startswith("observation.")}
    obs["task"] = batch["task"]
    if t > 0:
        obs["action"] = batch["action"][:, t - 1, 0]
    return obs


def stream(policy, batch: dict) -> torch.Tensor:
    """select_action over every step of the batch: (B, T, H, Da)."""
    b, t = batch["observation.state"].shape[:2]
    policy.reset(b)
    return torch.stack([policy.select_action(step_obs(batch, i)) for i in range(t)], dim=1)


def fit(policy, make_batch, steps: int = 150, lr: float = 3e-3):
    """Adam on ``policy(make_batch())``'s loss for ``steps`` steps; returns the policy in eval mode."""
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    policy.train()
    for _ in range(steps):
        loss, _ = policy(make_batch())
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy.eval()


def assert_reloads_with_head(policy, head: str, folder) -> None:
    """Saved and loaded, the policy keeps the auxiliary ``head``'s weights and acts on a state alone."""
    from prism.policies.registry import load_policy

    policy.save_pretrained(folder)
    loaded = load_policy(folder)
    assert torch.equal(getattr(loaded, head).weight, getattr(policy, head).weight)
    loaded.reset(1)
    chunk = loaded.select_action({"observation.state": torch.zeros(1, policy.config.state_dim)})
    assert chunk.shape == (1, policy.config.chunk_size, policy.config.action_dim) and torch.isfinite(chunk).all()


def tiny_training_run(run_dir, data_path, model: dict, data: dict):
    """``prism train`` for 4 steps of a tiny PRISM on ``data_path`` (one validation demo), with extra
    ``model`` / ``data`` fields; returns (policy folder, metrics.jsonl rows)."""
    import json

    from prism.run_config import RunConfig
    from prism.train import train

    cfg = RunConfig.from_dict({
        "name": "tiny", "output_dir": str(run_dir),
        "model": {"policy": "prism", "d_model": 16, "n_layers": 3, "n_heads": 2, "head_hidden": 32,
                  "memory_steps": 4, **model},
        "data": {"path": str(data_path), "encoder_id": "patch4", "memory_stride": 2, "chunk_size": 3,
                 "text_dim": 32, "val_demos": 1, **data},
        "train": {"max_steps": 4, "batch_size": 4, "warmup_steps": 1, "checkpoint_every": 2, "log_every": 2,
                  "progress": False, "tensorboard": False, "device": "cpu"}})
    policy_dir = train(cfg)
    rows = [json.loads(line) for line in (cfg.run_dir / "metrics.jsonl").read_text().splitlines()]
    return policy_dir, rows
