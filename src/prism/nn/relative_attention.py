"""Transformer-XL relative-position attention (Dai et al., 2019).

logit(i, j) = (q_i + u)^T k_j + (q_i + v)^T W_r R(i - j), with R a sinusoid of the distance
i - j and u, v learned per head: a query scores keys by how far back they are, not by
absolute position, which is what lets cached memory from earlier segments be reused. Keys
are [past keys (memory, earlier steps of the segment), the new queries' own keys], and a
query at absolute index P + i sees key j iff j <= P + i.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .attention import AttentionGate


def sinusoid(distances: Tensor, dim: int) -> Tensor:
    """(L,) integer distances -> (L, dim) sin/cos features."""
    inv_freq = 1.0 / (10000 ** (torch.arange(0, dim, 2, device=distances.device, dtype=torch.float32) / dim))
    angles = distances.float()[:, None] * inv_freq
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class RelativeAttention(nn.Module):
    def __init__(self, d_model: int, n_heads: int, gate: str = "none", logit_scale: float = 1.0,
                 token_drop: float = 0.0):
        super().__init__()
        self.n_heads, self.d_head, self.d_model = n_heads, d_model // n_heads, d_model
        self.scale = logit_scale / math.sqrt(self.d_head)
        self.token_drop = token_drop
        self.q = nn.Linear(d_model, d_model, bias=False)
        self.kv = nn.Linear(d_model, 2 * d_model, bias=False)
        self.r = nn.Linear(d_model, d_model, bias=False)
        self.u = nn.Parameter(torch.zeros(n_heads, self.d_head))
        self.v = nn.Parameter(torch.zeros(n_heads, self.d_head))
        self.out = nn.Linear(d_model, d_model, bias=False)
        self.gate = AttentionGate(d_model, gate) if gate in ("mlp", "linear", "blind") else None

    def _heads(self, x: Tensor) -> Tensor:
        b, l, _ = x.shape
        return x.view(b, l, self.n_heads, self.d_head).transpose(1, 2)

    def keys_values(self, h: Tensor) -> tuple[Tensor, Tensor]:
        """h (B, L, d) normalised layer inputs -> k, v (B, H, L, Dh)."""
        k, v = self.kv(h).chunk(2, dim=-1)
        return self._heads(k), self._heads(v)

    def forward(self, h: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """h (B, Lq, d) normalised queries' inputs; k, v (B, H, Lk, Dh) with the queries' own keys last."""
        b, lq, _ = h.shape
        lk = k.shape[2]
        past = lk - lq
        q = self._heads(self.q(h))
        dist = torch.arange(lk, device=h.device)
        r = self.r(sinusoid(dist, self.d_model)).view(lk, self.n_heads, self.d_head)
        pos_all = torch.einsum("bhqd,lhd->bhql", q + self.v[:, None], r)            # score per distance
        qi = past + torch.arange(lq, device=h.device)[:, None]
        rel = qi - torch.arange(lk, device=h.device)[None, :]                         # (Lq, Lk) distance i - j
        visible = rel >= 0
        pos = pos_all.gather(-1, rel.clamp_min(0).expand(b, self.n_heads, lq, lk))
        if self.training and self.token_drop > 0:
            drop = torch.rand(b, 1, 1, lk, device=h.device) < self.token_drop
            visible = visible & (~drop | (rel == 0))  # a query always keeps its own key
        bias = (pos * self.scale).masked_fill(~visible, float("-inf"))
        qu = q + self.u[:, None].to(q.dtype)
        z = F.scaled_dot_product_attention(qu, k.to(qu.dtype), v.to(qu.dtype), attn_mask=bias.to(qu.dtype),
                                           scale=self.scale)
        z = z.transpose(1, 2).reshape(b, lq, -1)
        if self.gate is not None:
            z = z * self.gate(h)
        return self.out(z)
