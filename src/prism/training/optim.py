"""AdamW with decoupled weight decay on matrices only, and a warm-up + cosine schedule."""

from __future__ import annotations

import math

import torch
from torch import nn


def build_adamw(model: nn.Module, lr: float, weight_decay: float, betas: tuple[float, float],
                eps: float, fused: bool = False) -> torch.optim.AdamW:
    """Weight decay on weight matrices (ndim >= 2); none on biases, norms and gates' scalars,
    whose decay only pulls them towards an arbitrary zero, nor on parameters a module marks
    ``_no_weight_decay`` (e.g. Mamba's A_log and D). Frozen parameters are left out."""
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (decay if p.dim() >= 2 and not getattr(p, "_no_weight_decay", False) else no_decay).append(p)
    if not decay and not no_decay:
        raise ValueError("the model has no trainable parameters (check train.freeze)")
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    kwargs = {"fused": True} if fused else {"foreach": False}  # foreach=False: same kernel order everywhere
    return torch.optim.AdamW(groups, lr=lr, betas=betas, eps=eps, **kwargs)


def lr_factor(step: int, total_steps: int, warmup_steps: int, min_ratio: float = 0.0) -> float:
    """Multiplier of the base lr before optimizer step ``step`` (0-based): linear warm-up from
    1/warmup to 1 over ``warmup_steps`` steps, then cosine from 1 down to ``min_ratio`` at the
    last step. A pure function of the step, so a resumed run needs no scheduler state."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    decay_steps = max(1, total_steps - warmup_steps - 1)
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr
