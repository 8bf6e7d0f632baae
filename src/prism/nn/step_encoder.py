"""Per-step pooling: one step's tokens (and the language prefix) -> one embedding.

The baselines that keep one vector per step in memory (LSTM, Mamba, Transformer-XL, SMT)
share this encoder, so they see exactly what PRISM's local encoder sees: the same
k_tot tokens, mixed by the same gated LLaMA blocks, then pooled by a one-query
perceiver resampler (attention pooling) instead of PRISM's summary tokens.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .blocks import Block
from .resampler import Resampler


class StepEncoder(nn.Module):
    def __init__(self, d_model: int, n_heads: int, n_blocks: int, **block_kwargs):
        super().__init__()
        self.blocks = nn.ModuleList(Block(d_model, n_heads, **block_kwargs) for _ in range(n_blocks))
        self.pool = Resampler(d_model, n_heads, num_queries=1)

    def forward(self, tokens: Tensor, prefix: Tensor | None = None) -> Tensor:
        """tokens (B, T, k, d) or (B, k, d); prefix (B, Lp, d) or None -> (B, T, d) or (B, d)."""
        single = tokens.dim() == 3
        if single:
            tokens = tokens[:, None]
        b, t, k, d = tokens.shape
        x = tokens.reshape(b * t, k, d)
        if prefix is not None:
            # every step sees the instruction: the prefix joins each step's local attention
            x = torch.cat([prefix.repeat_interleave(t, dim=0), x], dim=1)
        for blk in self.blocks:
            x = blk(x)
        pooled = self.pool(x)[:, 0].reshape(b, t, d)
        return pooled[:, 0] if single else pooled
