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
