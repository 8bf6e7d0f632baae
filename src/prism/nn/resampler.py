"""Perceiver-style resampler: learned queries cross-attend to one step's tokens.

It compresses k_tot tokens into ``num_queries`` summary tokens; the compression factor of
the memory is k_tot / (summary tokens kept per step).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .attention import Attention
from .blocks import SwiGLU


class Resampler(nn.Module):
    def __init__(self, d_model: int, n_heads: int, num_queries: int, ffn_mult: float = 0.0):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_queries, d_model) * 0.02)
        self.norm_q = nn.RMSNorm(d_model)
        self.norm_kv = nn.RMSNorm(d_model)
        self.cross = Attention(d_model, n_heads, gate="none")
        # Cross-attention only by default: keeps PRISM's parameter count within a few percent
        # of the flat baselines; ffn_mult > 0 adds a SwiGLU after it.
        self.ffn = nn.Sequential(nn.RMSNorm(d_model), SwiGLU(d_model, ffn_mult)) if ffn_mult > 0 else None

    @property
    def num_queries(self) -> int:
        return self.queries.shape[0]

    def forward(self, tokens: Tensor) -> Tensor:
        """tokens (N, k, d) -> summaries (N, num_queries, d)."""
        q = self.queries[None].expand(tokens.shape[0], -1, -1)
        x = q + self.cross(self.norm_q(q), context=self.norm_kv(tokens))
        return x if self.ffn is None else x + self.ffn(x)
