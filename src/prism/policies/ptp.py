"""Past-Token Prediction (Torne et al., 2025) as a switch on the transformer policies.

An auxiliary head predicts, from each step's feature, the actions executed at earlier steps;
its loss (weight ``ptp_weight``) is added to the behaviour-cloning loss, pushing the memory
to keep what the policy did. It changes training only: inference, streaming and the memory
state are those of the backbone.

The executed previous action a_{t-1} is already an input token at step t (every policy in
this project gets it), so predicting it would be a copy; the targets are the ``ptp_steps``
actions before it, a_{t-2} .. a_{t-1-P}, which the policy can only recover from memory.
Targets outside the window or padded are masked out.

``ptp`` is the flat causal transformer (``full``) + PTP, as in the paper (a transformer
policy); ``prism-ptp`` adds it to PRISM. ``ptp_weight=0`` switches the loss off.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch
from torch import Tensor, nn

from ..config import ConfigError
from ..nn.heads import bc_loss
from .base import _get_mask
from .prism import PrismConfig, PrismPolicy
from .registry import register_policy
from .step_pooled import positive_int


@dataclass
class PtpConfig(PrismConfig):
    """ptp_weight: weight of the past-action loss (0 = off); ptp_steps: past actions predicted;
    ptp_hidden: hidden width of the past-action MLP head."""

    ptp_weight: float = 1.0
    ptp_steps: int = 4
    ptp_hidden: int = 256

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.ptp_weight, (int, float)) or isinstance(self.ptp_weight, bool) or self.ptp_weight < 0:
            raise ConfigError(f"ptp_weight must be a number >= 0, got {self.ptp_weight!r}")
        positive_int(self, "ptp_steps", "ptp_hidden")


class PtpPolicy(PrismPolicy):
    config_class = PtpConfig

    def __init__(self, config: PtpConfig, name: str | None = None):
        super().__init__(config, name or "ptp")
        cfg = config
        self.past_head = nn.Sequential(nn.RMSNorm(cfg.d_model), nn.Linear(cfg.d_model, cfg.ptp_hidden), nn.GELU(),
                                       nn.Linear(cfg.ptp_hidden, cfg.ptp_steps * cfg.action_dim))

    def past_targets(self, batch: Mapping[str, Any], valid_steps: Tensor) -> tuple[Tensor, Tensor]:
        """(targets (B, T, P, Da) normalised, valid (B, T, P)): entry j is the action executed at t-2-j."""
        cfg = self.config
        act = batch["action"]
        executed = self.normalizer.action((act[:, :, 0] if act.dim() == 4 else act).float())
        b, t = valid_steps.shape
        ok = valid_steps.clone()
        if act.dim() == 4 and "action_is_pad" in batch:
            ok &= ~_get_mask(batch, "action_is_pad", tuple(act.shape[:3]), act.device)[:, :, 0]
        targets = executed.new_zeros(b, t, cfg.ptp_steps, cfg.action_dim)
        valid = torch.zeros(b, t, cfg.ptp_steps, dtype=torch.bool, device=act.device)
        for j in range(cfg.ptp_steps):
            lag = j + 2
            if lag >= t:
                break
            targets[:, lag:, j] = executed[:, :-lag]
            valid[:, lag:, j] = ok[:, :-lag] & valid_steps[:, lag:]
        return targets, valid

    def auxiliary_loss(self, features: Tensor, batch: Mapping[str, Any], valid_steps: Tensor) -> dict[str, Tensor]:
        cfg = self.config
        if cfg.ptp_weight == 0:
            return {}
        pred = self.past_head(features).unflatten(-1, (cfg.ptp_steps, cfg.action_dim))
        targets, valid = self.past_targets(batch, valid_steps)
        kind = cfg.loss if cfg.loss in ("l1", "l2") else "l1"  # the past head predicts means only
        return {"ptp_loss": cfg.ptp_weight * bc_loss(kind, pred, None, targets, valid)}


register_policy("ptp", PtpPolicy, "Past-Token Prediction: flat causal transformer + auxiliary past-action loss",
                backbone="full")
register_policy("prism-ptp", PtpPolicy, "PRISM + Past-Token Prediction auxiliary loss")
