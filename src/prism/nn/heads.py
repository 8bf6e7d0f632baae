"""Action-chunk head and the behavior-cloning losses."""

from __future__ import annotations

import math

from torch import Tensor, nn


class ActionChunkHead(nn.Module):
    """2-layer MLP: feature (..., d) -> chunk (..., H, Da) [and log-std for the Gaussian loss]."""

    def __init__(self, d_model: int, hidden: int, chunk_size: int, action_dim: int, gaussian: bool):
        super().__init__()
        self.chunk_size, self.action_dim, self.gaussian = chunk_size, action_dim, gaussian
        out = chunk_size * action_dim * (2 if gaussian else 1)
        self.net = nn.Sequential(nn.RMSNorm(d_model), nn.Linear(d_model, hidden), nn.GELU(), nn.Linear(hidden, out))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        y = self.net(x).unflatten(-1, (self.chunk_size, -1))
        if self.gaussian:
            mean, log_std = y.chunk(2, dim=-1)
            return mean, log_std.clamp(-7.0, 2.0)
        return y, None


def bc_loss(kind: str, pred: Tensor, log_std: Tensor | None, target: Tensor, valid: Tensor) -> Tensor:
    """Mean per-element loss over valid (not padded) chunk entries. valid: pred.shape[:-1]."""
    if kind == "l1":
        per = (pred - target).abs()
    elif kind == "l2":
        per = (pred - target).square()
    elif kind == "gaussian":
        per = 0.5 * ((target - pred) / log_std.exp()).square() + log_std + 0.5 * math.log(2 * math.pi)
    else:
        raise ValueError(f"unknown loss {kind!r}")
    w = valid.to(per.dtype)[..., None].expand_as(per)
    return (per * w).sum() / w.sum().clamp_min(1.0)
