"""Rotary embeddings, gated multi-head attention, the attention mask rule and the KV cache.

One mask rule (:func:`attention_mask`) serves every temporal attention in the project, in
training and in streaming alike: a key is visible to a query when it is not later in token
order, lies within the memory budget, lies within the sliding window or is a global token,
and is not padding. Streaming keeps the keys' metadata next to their cached keys/values and
applies the same rule, which is why streaming equals the batched forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


# --------------------------------------------------------------------------------------------
# Attention kernel: fused SDPA (default) or materialising softmax(QK^T)V
# --------------------------------------------------------------------------------------------
ATTENTION_IMPLS = ("sdpa", "math")
_attention_impl = "sdpa"


class attention_impl:
    """Context manager choosing how every Attention layer computes its scores.

    "sdpa" (default): ``F.scaled_dot_product_attention``, which picks a fused kernel (flash or
    memory-efficient: memory linear in sequence length). "math": the scores and the softmax are
    materialised as (B, H, Lq, Lk) tensors, memory quadratic in sequence length. Both give the same
    outputs; "math" exists to reproduce efficiency protocols that compare with standard attention.
    """

    def __init__(self, impl: str):
        if impl not in ATTENTION_IMPLS:
            raise ValueError(f"attention impl must be one of {ATTENTION_IMPLS}, got {impl!r}")
        self.impl = impl

    def __enter__(self):
        global _attention_impl
        self._prev, _attention_impl = _attention_impl, self.impl
        return self

    def __exit__(self, *exc):
        global _attention_impl
        _attention_impl = self._prev
        return False


def _math_attention(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None, is_causal: bool, scale: float) -> Tensor:
    scores = (q * scale) @ k.transpose(-2, -1)  # the one (B, H, Lq, Lk) tensor, masked in place
    if is_causal:
        lq, lk = scores.shape[-2:]
        mask = torch.ones(lq, lk, dtype=torch.bool, device=q.device).tril(lk - lq)
    if mask is not None:
        if mask.dtype == torch.bool:
            scores.masked_fill_(~mask, float("-inf"))
        else:
            scores += mask
    return scores.softmax(-1) @ v


# --------------------------------------------------------------------------------------------
# Rotary position embedding over time
# --------------------------------------------------------------------------------------------
def rope_angles(positions: Tensor, dim: int, base: float = 10000.0) -> tuple[Tensor, Tensor]:
    """cos/sin of shape (..., L, dim/2) for integer or float positions of shape (..., L)."""
    inv_freq = 1.0 / (base ** (torch.arange(0, dim, 2, device=positions.device, dtype=torch.float32) / dim))
    angles = positions.to(torch.float32)[..., None] * inv_freq
    return angles.cos(), angles.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate pairs of channels of x (B, H, L, Dh) by the angles (B or 1, L, Dh/2)."""
    if cos.dim() == 2:
        cos, sin = cos[None], sin[None]
    cos, sin = cos[:, None].to(x.dtype), sin[:, None].to(x.dtype)  # (B, 1, L, Dh/2)
    x1, x2 = x[..., 0::2], x[..., 1::2]
    out = torch.stack((x1 * cos - x2 * sin, x1 * sin + x2 * cos), dim=-1)
    return out.flatten(-2)


# --------------------------------------------------------------------------------------------
# Token metadata and the mask rule
# --------------------------------------------------------------------------------------------
@dataclass
class TokenMeta:
    """Per-token facts the mask rule needs. Shapes (B, L) (``order`` may be (L,)).

    order      position in the flattened token sequence (larger = later)
    step       absolute timestep of the token (prefix tokens: any value, see ``is_prefix``)
    is_global  visible beyond the sliding window (hybrid attention)
    is_pad     padding: invisible to every query but itself
    is_prefix  language prefix: always visible, never expires from memory
    """

    order: Tensor
    step: Tensor
    is_global: Tensor
    is_pad: Tensor
    is_prefix: Tensor

    def cat(self, other: "TokenMeta") -> "TokenMeta":
        return TokenMeta(*(torch.cat([a, b], dim=-1) for a, b in zip(self.astuple(), other.astuple())))

    def astuple(self) -> tuple[Tensor, ...]:
        return (self.order, self.step, self.is_global, self.is_pad, self.is_prefix)

    def select(self, keep: Tensor) -> "TokenMeta":
        """Keep tokens where ``keep`` (L,) is True."""
        return TokenMeta(*(t[..., keep] for t in self.astuple()))


def attention_mask(q: TokenMeta, k: TokenMeta, memory_steps: int, window_steps: int | None = None) -> Tensor:
    """Boolean mask (B, 1, Lq, Lk): True where query i may attend key j."""
    # every comparison broadcasts (Lq, 1) against (1, Lk) straight into a bool (Lq, Lk):
    # no (Lq, Lk) integer temporaries, which matter at 10^4-10^5 tokens
    dq = q.order[..., :, None]
    dk = k.order[..., None, :]
    causal = dk <= dq
    qs, ks = q.step[..., :, None], k.step[..., None, :]
    in_memory = ks > qs - memory_steps
    if window_steps is not None:
        in_memory &= (ks > qs - window_steps) | k.is_global[..., None, :]
    visible = causal & ((in_memory & ~k.is_pad[..., None, :]) | k.is_prefix[..., None, :])
    visible |= dq == dk  # a padded query still sees itself: no empty softmax rows
    if visible.dim() == 2:
        visible = visible[None]
    return visible[:, None]


def cached_key_visibility(k: TokenMeta, step: int, memory_steps: int, window_steps: int | None = None) -> Tensor:
    """(B, Lk) bool: which cached keys a query at ``step`` may attend (cached keys are all earlier)."""
    age = step - k.step
    vis = age < memory_steps
    if window_steps is not None:
        vis &= (age < window_steps) | k.is_global
    return (vis & ~k.is_pad) | k.is_prefix


# --------------------------------------------------------------------------------------------
# KV cache
# --------------------------------------------------------------------------------------------
class KVCache:
    """Keys/values of one attention layer plus the metadata the mask rule needs.

    ``trim`` drops keys that no future query can see (older than the memory budget, or
    outside the sliding window and not global). Prefix keys never expire.
    """

    def __init__(self) -> None:
        self.k: Tensor | None = None
        self.v: Tensor | None = None
        self.meta: TokenMeta | None = None

    def append(self, k: Tensor, v: Tensor, meta: TokenMeta) -> tuple[Tensor, Tensor, TokenMeta]:
        if self.k is None:
            self.k, self.v, self.meta = k, v, meta
        else:
            self.k = torch.cat([self.k, k], dim=2)
            self.v = torch.cat([self.v, v], dim=2)
            self.meta = self.meta.cat(meta)
        return self.k, self.v, self.meta

    def trim(self, next_step: int, memory_steps: int, window_steps: int | None = None) -> None:
        """Keep what a query at ``next_step`` could still attend."""
        if self.meta is None:
            return
        step = self.meta.step[0]
        age = next_step - step
        keep = age < memory_steps
        if window_steps is not None:
            keep = keep & ((age < window_steps) | self.meta.is_global[0])
        keep = keep | self.meta.is_prefix[0]
        if bool(keep.all()):
            return
        self.k, self.v = self.k[:, :, keep], self.v[:, :, keep]
        self.meta = self.meta.select(keep)

    @property
    def num_tokens(self) -> int:
        return 0 if self.k is None else self.k.shape[2]

    @property
    def nbytes(self) -> int:
        if self.k is None:
            return 0
        return self.k.numel() * self.k.element_size() + self.v.numel() * self.v.element_size()


# --------------------------------------------------------------------------------------------
# Gated attention
# --------------------------------------------------------------------------------------------
class AttentionGate(nn.Module):
    """g(x) in (0,1): feature-wise MLP (paper), one linear layer, or one scalar per layer."""

    def __init__(self, d_model: int, kind: str):
        super().__init__()
        self.kind = kind
        if kind == "mlp":
            self.net = nn.Sequential(nn.Linear(d_model, d_model), nn.SiLU(), nn.Linear(d_model, d_model))
        elif kind == "linear":
            self.net = nn.Linear(d_model, d_model)
        elif kind == "blind":
            self.logit = nn.Parameter(torch.zeros(1))
        else:
            raise ValueError(f"no gate module for gate={kind!r}")

    def forward(self, x: Tensor) -> Tensor:
        if self.kind == "blind":
            return torch.sigmoid(self.logit).expand(x.shape[:-1] + (1,))
        return torch.sigmoid(self.net(x))


class Attention(nn.Module):
    """Multi-head attention with optional RoPE, post-attention gate, sink and token drop.

    ``y = W_o (g(x) * softmax(QK^T * s / sqrt(d_h)) V)``. With ``gate="sink"`` a learned
    key per head with a zero value lets a head attend to nothing instead of being gated.
    """

    def __init__(self, d_model: int, n_heads: int, gate: str = "mlp", logit_scale: float = 1.0,
                 token_drop: float = 0.0, kv_dim: int | None = None):
        super().__init__()
        self.n_heads, self.d_head = n_heads, d_model // n_heads
        self.scale = logit_scale / math.sqrt(self.d_head)
        self.token_drop = token_drop
        kv_dim = kv_dim or d_model
        self.q = nn.Linear(d_model, d_model, bias=False)
        self.kv = nn.Linear(kv_dim, 2 * d_model, bias=False)
        self.out = nn.Linear(d_model, d_model, bias=False)
        self.gate = AttentionGate(d_model, gate) if gate in ("mlp", "linear", "blind") else None
        self.sink_key = nn.Parameter(torch.zeros(n_heads, self.d_head)) if gate == "sink" else None
        self.last_gate: Tensor | None = None  # mean gate value of the last call (for traces)

    def _heads(self, x: Tensor) -> Tensor:
        b, l, _ = x.shape
        return x.view(b, l, self.n_heads, self.d_head).transpose(1, 2)

    def forward(self, x: Tensor, context: Tensor | None = None, *, rope_q: tuple[Tensor, Tensor] | None = None,
                rope_k: tuple[Tensor, Tensor] | None = None, mask: Tensor | None = None,
                is_causal: bool = False, cache: KVCache | None = None,
                meta: TokenMeta | None = None) -> Tensor:
        """x: (B, Lq, d) queries (and keys/values unless ``context`` is given).

        With ``cache`` the new keys/values are appended and attention runs over the whole
        cache; the caller passes ``mask`` built for (new queries, all cached keys).
        """
        b, lq, _ = x.shape
        q = self._heads(self.q(x))
        k, v = self.kv(x if context is None else context).chunk(2, dim=-1)
        k, v = self._heads(k), self._heads(v)
        if rope_q is not None:
            q = apply_rope(q, *rope_q)
        if rope_k is not None:
            k = apply_rope(k, *rope_k)
        if cache is not None:
            k, v, _ = cache.append(k, v, meta)
        if self.training and self.token_drop > 0:
            lk = k.shape[2]
            drop = torch.rand(b, 1, 1, lk, device=x.device) < self.token_drop
            if mask is None:
                mask = torch.ones(1, 1, lq, lk, dtype=torch.bool, device=x.device)
                if is_causal:
                    mask = mask.tril(lk - lq)
                is_causal = False
            # a query always keeps its own key, so no softmax row is left empty
            diag = torch.arange(lk, device=x.device) == (lk - lq + torch.arange(lq, device=x.device))[:, None]
            mask = mask & (~drop | diag)
        if self.sink_key is not None:
            sink_k = self.sink_key[None, :, None, :].expand(b, -1, 1, -1).to(k.dtype)
            k = torch.cat([sink_k, k], dim=2)
            v = torch.cat([torch.zeros_like(v[:, :, :1]), v], dim=2)
            lk = k.shape[2] - 1
            if mask is None:
                mask = torch.ones(1, 1, lq, lk, dtype=torch.bool, device=x.device)
                if is_causal:
                    mask = mask.tril(lk - lq)
                is_causal = False
            mask = torch.cat([torch.ones_like(mask[..., :1]).expand(*mask.shape[:-1], 1), mask], dim=-1)
        if _attention_impl == "math":
            z = _math_attention(q, k, v, mask, is_causal and mask is None, self.scale)
        else:
            z = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal and mask is None,
                                               scale=self.scale)
        z = z.transpose(1, 2).reshape(b, lq, -1)
        if self.gate is not None:
            g = self.gate(x)
            self.last_gate = g.detach().mean(-1)  # (B, Lq): feature-mean gate per token
            z = z * g
        return self.out(z)
