"""Exponential moving average of a model's parameters (buffers are copied, not averaged)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class EMA:
    """``shadow = d * shadow + (1 - d) * param`` with d ramped up as min(decay, (1+k)/(10+k)),
    so the average is not dominated by the random initialisation early in training."""

    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.updates = 0
        self.shadow = {k: v.detach().clone().float() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        params = dict(model.named_parameters())
        for k, v in model.state_dict().items():
            if k in params and torch.is_floating_point(v):
                self.shadow[k].mul_(d).add_(v.detach().float(), alpha=1 - d)
            else:
                self.shadow[k].copy_(v.detach())

    def state_dict(self) -> dict[str, Tensor]:
        return {f"ema.{k}": v for k, v in self.shadow.items()}

    def load_state_dict(self, tensors: dict[str, Tensor], updates: int) -> None:
        missing = [k for k in self.shadow if f"ema.{k}" not in tensors]
        if missing:
            raise ValueError(f"checkpoint has no EMA weights for {missing[:3]}... (was it trained without "
                             "train.ema_decay?)")
        for k in self.shadow:
            self.shadow[k].copy_(tensors[f"ema.{k}"])
        self.updates = updates

    def copy_to(self, model: nn.Module) -> None:
        """Load the averaged weights into ``model`` (cast to its dtypes)."""
        state = model.state_dict()
        model.load_state_dict({k: self.shadow[k].to(state[k].dtype) for k in state})
