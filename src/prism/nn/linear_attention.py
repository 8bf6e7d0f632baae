"""Causal linear attention (Katharopoulos et al., 2020) and its LLaMA-style block.

softmax(q k^T) is replaced by phi(q) phi(k)^T with phi = elu + 1, so causal attention is a
running sum: S_i = sum_{j<=i} phi(k_j) v_j^T, z_i = sum_{j<=i} phi(k_j), out_i =
phi(q_i) S_i / (phi(q_i) z_i). A window is computed in chunks (quadratic inside a chunk,
the running state across chunks); streaming feeds each step's tokens as one chunk on top of
the state, so both give the same numbers. Padded (or dropped) keys get phi(k) = 0: they add
nothing to the state, whatever their position, so padding needs no special layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .attention import AttentionGate
from .blocks import SwiGLU


@dataclass
class LinearState:
    """Running sums of one layer: kv (B, H, Dh, Dh) and the normaliser z (B, H, Dh)."""

    kv: Tensor
    z: Tensor

    @property
    def nbytes(self) -> int:
        return self.kv.numel() * self.kv.element_size() + self.z.numel() * self.z.element_size()


def _phi(x: Tensor) -> Tensor:
    return F.elu(x) + 1.0


def causal_linear_attention(q: Tensor, k: Tensor, v: Tensor, key_weight: Tensor, state: LinearState | None,
                            chunk: int = 64, eps: float = 1e-6) -> tuple[Tensor, LinearState]:
    """q, k, v (B, H, L, Dh) (q, k already feature-mapped); key_weight (B, L) in {0, 1}."""
    b, h, l, dh = q.shape
    k = k * key_weight[:, None, :, None].to(k.dtype)
    pad = (-l) % chunk
    if pad:
        q, k, v = (F.pad(x, (0, 0, 0, pad)) for x in (q, k, v))
    n = (l + pad) // chunk
    qc, kc, vc = (x.reshape(b, h, n, chunk, dh) for x in (q, k, v))
    kv_chunk = kc.transpose(-1, -2) @ vc                       # (B, H, n, Dh, Dh)
    z_chunk = kc.sum(dim=3)                                    # (B, H, n, Dh)
    kv0 = torch.zeros(b, h, 1, dh, dh, dtype=q.dtype, device=q.device) if state is None else state.kv[:, :, None]
    z0 = torch.zeros(b, h, 1, dh, dtype=q.dtype, device=q.device) if state is None else state.z[:, :, None]
    kv_before = torch.cat([kv0, kv_chunk], dim=2).cumsum(dim=2)  # state before chunk c at index c
    z_before = torch.cat([z0, z_chunk], dim=2).cumsum(dim=2)
    tril = torch.ones(chunk, chunk, dtype=torch.bool, device=q.device).tril()
    scores = (qc @ kc.transpose(-1, -2)).masked_fill(~tril, 0.0)  # (B, H, n, C, C)
    num = scores @ vc + qc @ kv_before[:, :, :-1]
    den = scores.sum(-1) + (qc * z_before[:, :, :-1, None, :]).sum(-1)
    out = (num / (den[..., None] + eps)).reshape(b, h, n * chunk, dh)[:, :, :l]
    return out, LinearState(kv_before[:, :, -1], z_before[:, :, -1])


class LinearAttention(nn.Module):
    """Multi-head causal linear attention with the project's optional post-attention gate."""

    def __init__(self, d_model: int, n_heads: int, gate: str = "mlp", token_drop: float = 0.0, chunk: int = 64):
        super().__init__()
        self.n_heads, self.d_head, self.chunk, self.token_drop = n_heads, d_model // n_heads, chunk, token_drop
        self.q = nn.Linear(d_model, d_model, bias=False)
        self.kv = nn.Linear(d_model, 2 * d_model, bias=False)
        self.out = nn.Linear(d_model, d_model, bias=False)
        self.gate = AttentionGate(d_model, gate) if gate in ("mlp", "linear", "blind") else None

    def _heads(self, x: Tensor) -> Tensor:
        b, l, _ = x.shape
        return x.view(b, l, self.n_heads, self.d_head).transpose(1, 2)

    def forward(self, x: Tensor, valid: Tensor, state: LinearState | None = None) -> tuple[Tensor, LinearState]:
        """x (B, L, d), valid (B, L) bool: tokens whose keys enter the state."""
        b, l, _ = x.shape
        k, v = self.kv(x).chunk(2, dim=-1)
        weight = valid.to(x.dtype)
        if self.training and self.token_drop > 0:
            weight = weight * (torch.rand(b, l, device=x.device) >= self.token_drop).to(x.dtype)
        z, state = causal_linear_attention(_phi(self._heads(self.q(x))), _phi(self._heads(k)), self._heads(v),
                                           weight, state, self.chunk)
        z = z.transpose(1, 2).reshape(b, l, -1)
        if self.gate is not None:
            z = z * self.gate(x)
        return self.out(z), state


class LinearAttentionBlock(nn.Module):
    """RMSNorm -> linear attention -> residual, RMSNorm -> SwiGLU -> residual."""

    def __init__(self, d_model: int, n_heads: int, *, gate: str = "mlp", ffn_mult: float = 8 / 3,
                 dropout: float = 0.0, token_drop: float = 0.0):
        super().__init__()
        self.norm_attn = nn.RMSNorm(d_model)
        self.attn = LinearAttention(d_model, n_heads, gate=gate, token_drop=token_drop)
        self.norm_ffn = nn.RMSNorm(d_model)
        self.ffn = SwiGLU(d_model, ffn_mult, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, valid: Tensor, state: LinearState | None = None) -> tuple[Tensor, LinearState]:
        y, state = self.attn(self.norm_attn(x), valid, state)
        x = x + self.drop(y)
        return x + self.ffn(self.norm_ffn(x)), state
