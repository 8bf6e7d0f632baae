"""Normalised pixel coordinates of objects -> tokens (Fourier features + MLP + object identity)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class CoordinateEmbedding(nn.Module):
    """coords (..., M, 2) in [0, 1] (u right, v down) -> (..., M, d).

    Fourier features at ``frequencies`` octaves resolve positions far finer than a linear
    map of two numbers; a learned embedding per object slot says which object a token is;
    a learned ``missing`` token replaces objects that are not detected / not in view.
    """

    def __init__(self, d_model: int, num_objects: int, frequencies: int = 8):
        super().__init__()
        self.register_buffer("freqs", (2.0 ** torch.arange(frequencies)) * math.pi, persistent=False)
        width = 2 + 4 * frequencies
        self.mlp = nn.Sequential(nn.Linear(width, d_model), nn.SiLU(), nn.Linear(d_model, d_model))
        self.object_embed = nn.Parameter(torch.randn(num_objects, d_model) * 0.02)
        self.missing = nn.Parameter(torch.zeros(d_model))

    def forward(self, coords: Tensor, missing: Tensor | None = None) -> Tensor:
        angles = coords[..., None] * self.freqs                                  # (..., M, 2, F)
        feats = torch.cat([coords, angles.sin().flatten(-2), angles.cos().flatten(-2)], dim=-1)
        x = self.mlp(feats)
        if missing is not None:
            x = torch.where(missing[..., None], self.missing.to(x.dtype), x)
        return x + self.object_embed
