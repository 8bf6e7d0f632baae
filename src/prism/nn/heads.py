"""Action-chunk head and the behavior-cloning losses."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

LOG_STD_RANGE = (-7.0, 2.0)
# A mixture's components may not sharpen as far: a near-deterministic expert would otherwise let
# one component collapse onto its training targets (the likelihood grows without bound).
GMM_LOG_STD_RANGE = (-5.0, 2.0)
MODE_LOSSES = ("gmm", "wta")  # heads that pick one of several whole-chunk components


class Mixture(NamedTuple):
    """M whole-chunk components: means and log-stds (..., M, H, Da; log-stds only for "gmm"),
    logits (..., M)."""

    means: Tensor
    log_std: Tensor | None
    logits: Tensor


class ActionChunkHead(nn.Module):
    """2-layer MLP: feature (..., d) -> chunk (..., H, Da), plus what the loss needs besides it.

    ``loss`` "l1" / "l2": nothing; "gaussian": a log-std per entry; "gmm": a mixture of
    ``components`` Gaussians over the whole chunk; "wta": ``components`` candidate chunks and a
    score for each (winner-take-all). For the last two the chunk returned is the most probable
    component's. One choice per chunk (not per action) keeps a chunk inside one mode: where
    demonstrations split (left drawer or right drawer) the head commits to one instead of
    averaging them into a motion that reaches neither.
    """

    def __init__(self, d_model: int, hidden: int, chunk_size: int, action_dim: int, loss: str = "l1",
                 components: int = 1):
        super().__init__()
        self.chunk_size, self.action_dim, self.loss = chunk_size, action_dim, loss
        self.components = components if loss in MODE_LOSSES else 1
        per_chunk = chunk_size * action_dim
        out = {"gaussian": 2 * per_chunk, "gmm": self.components * (2 * per_chunk + 1),
               "wta": self.components * (per_chunk + 1)}.get(loss, per_chunk)
        self.net = nn.Sequential(nn.RMSNorm(d_model), nn.Linear(d_model, hidden), nn.GELU(), nn.Linear(hidden, out))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor | Mixture | None]:
        y = self.net(x)
        if self.loss in MODE_LOSSES:
            m, gmm = self.components, self.loss == "gmm"
            logits = y[..., :m]
            rest = y[..., m:].unflatten(-1, (m, self.chunk_size, (1 + gmm) * self.action_dim))
            means, log_std = rest.chunk(2, dim=-1) if gmm else (rest, None)
            mix = Mixture(means, log_std.clamp(*GMM_LOG_STD_RANGE) if gmm else None, logits)
            best = logits.argmax(-1)[..., None, None, None].expand(*means.shape[:-3], 1, *means.shape[-2:])
            return means.gather(-3, best).squeeze(-3), mix
        y = y.unflatten(-1, (self.chunk_size, -1))
        if self.loss == "gaussian":
            mean, log_std = y.chunk(2, dim=-1)
            return mean, log_std.clamp(*LOG_STD_RANGE)
        return y, None


def _gaussian_nll(target: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    return 0.5 * ((target - mean) / log_std.exp()).square() + log_std + 0.5 * math.log(2 * math.pi)


def bc_loss(kind: str, pred: Tensor, extra: Tensor | Mixture | None, target: Tensor, valid: Tensor) -> Tensor:
    """Mean per-element loss over valid (not padded) chunk entries. valid: pred.shape[:-1].
    ``extra``: the head's second output (log-std for "gaussian", the :class:`Mixture` for "gmm" and
    "wta"). "wta" adds the mean cross-entropy of the scores over chunks with a valid entry."""
    w = valid.to(pred.dtype)[..., None].expand_as(pred)
    if kind == "gmm":
        # -log sum_m pi_m prod_{valid entries} N(target | mu_m, sigma_m), per chunk, over valid entries
        per = _gaussian_nll(target.unsqueeze(-3), extra.means, extra.log_std)  # (..., M, H, Da)
        log_lik = -(per * w.unsqueeze(-3)).sum((-2, -1))                       # (..., M)
        nll = -torch.logsumexp(torch.log_softmax(extra.logits, -1) + log_lik, -1)
        return nll.sum() / w.sum().clamp_min(1.0)
    if kind == "wta":
        # the candidate nearest the demonstration (L1) learns from it, and the scores learn to
        # name that candidate: as fast as L1 regression, without averaging the modes
        err = ((extra.means - target.unsqueeze(-3)).abs() * w.unsqueeze(-3)).sum((-2, -1))  # (..., M)
        winner = err.detach().argmin(-1)
        nearest = err.gather(-1, winner[..., None]).squeeze(-1)
        choice = nn.functional.cross_entropy(extra.logits.flatten(0, -2), winner.flatten(), reduction="none")
        has = (w.sum((-2, -1)) > 0).to(pred.dtype).flatten()  # chunks with a valid entry
        return nearest.sum() / w.sum().clamp_min(1.0) + (choice * has).sum() / has.sum().clamp_min(1.0)
    if kind == "l1":
        per = (pred - target).abs()
    elif kind == "l2":
        per = (pred - target).square()
    elif kind == "gaussian":
        per = _gaussian_nll(target, pred, extra)
    else:
        raise ValueError(f"unknown loss {kind!r}")
    return (per * w).sum() / w.sum().clamp_min(1.0)
