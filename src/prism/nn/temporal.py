"""A causal transformer stack over time: the part of every attention backbone that sees memory.

Input is c tokens per step (all of a step's tokens for the flat baselines, the compressed
tokens for PRISM's global encoder) plus an optional static language prefix. Tokens carry
their absolute timestep as the rotary position; the prefix is unrotated. The same stack
runs a whole window at once (training, ``predict_action_chunk``) or one step at a time with
a KV cache (streaming), and both apply :func:`attention_mask`, so they agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .attention import KVCache, TokenMeta, attention_mask, cached_key_visibility, rope_angles
from .blocks import Block


@dataclass
class StackState:
    caches: list[KVCache]
    next_order: int = 0

    @property
    def nbytes(self) -> int:
        return sum(c.nbytes for c in self.caches)

    @property
    def num_tokens(self) -> int:
        return self.caches[0].num_tokens if self.caches else 0


def _meta(b: int, order: Tensor, step: Tensor, is_pad: Tensor, c: int, is_prefix: bool) -> TokenMeta:
    idx = torch.arange(order.shape[-1], device=order.device)
    is_global = (idx % c == c - 1).expand(b, -1) if not is_prefix else torch.zeros(b, order.shape[-1], dtype=torch.bool, device=order.device)
    prefix = torch.full((b, order.shape[-1]), is_prefix, dtype=torch.bool, device=order.device)
    return TokenMeta(order.expand(b, -1), step, is_global, is_pad, prefix)


class CausalStack(nn.Module):
    """``n_blocks`` gated LLaMA blocks, token-causal, with memory budget and optional window.

    window_steps: None for full causal attention over memory; an int for Longformer-style
    hybrid attention (sliding window of that many steps, plus each step's last token as a
    global token visible to every later token within the memory budget).
    """

    def __init__(self, n_blocks: int, d_model: int, n_heads: int, memory_steps: int, *,
                 window_steps: int | None = None, rope_base: float = 10000.0, **block_kwargs):
        super().__init__()
        self.blocks = nn.ModuleList(Block(d_model, n_heads, **block_kwargs) for _ in range(n_blocks))
        self.memory_steps, self.window_steps = memory_steps, window_steps
        self.d_head, self.rope_base = d_model // n_heads, rope_base

    # ------------------------------------------------------------------ whole window -------
    def forward(self, x: Tensor, prefix: Tensor | None, timestep: Tensor, step_pad: Tensor) -> Tensor:
        """x (B, T, c, d), prefix (B, Lp, d) or None, timestep/step_pad (B, T) -> (B, T, c, d)."""
        b, t, c, d = x.shape
        dev = x.device
        seq = x.reshape(b, t * c, d)
        tok_step = timestep.repeat_interleave(c, dim=1)
        tok_pad = step_pad.repeat_interleave(c, dim=1)
        lp = 0 if prefix is None else prefix.shape[1]
        meta = _meta(b, torch.arange(lp, lp + t * c, device=dev), tok_step, tok_pad, c, False)
        pos = tok_step
        if prefix is not None:
            pmeta = _meta(b, torch.arange(lp, device=dev), torch.zeros(b, lp, dtype=torch.long, device=dev),
                          torch.zeros(b, lp, dtype=torch.bool, device=dev), c, True)
            meta = pmeta.cat(meta)
            seq = torch.cat([prefix, seq], dim=1)
            pos = torch.cat([torch.zeros(b, lp, dtype=pos.dtype, device=dev), pos], dim=1)
        span = int((timestep.max(1).values - timestep.min(1).values).max()) if t > 0 else 0
        fast = self.window_steps is None and not bool(step_pad.any()) and span < self.memory_steps
        mask = None if fast else attention_mask(meta, meta, self.memory_steps, self.window_steps)
        rope = rope_angles(pos, self.d_head, self.rope_base)
        for blk in self.blocks:
            seq = blk(seq, rope=rope, mask=mask, is_causal=fast)
        return seq[:, lp:].reshape(b, t, c, d)

    # ------------------------------------------------------------------ streaming ----------
    def new_state(self) -> StackState:
        return StackState([KVCache() for _ in self.blocks])

    def step(self, x: Tensor, prefix: Tensor | None, t: int, state: StackState) -> Tensor:
        """x (B, c, d): the new step's tokens; ``prefix`` is consumed on the first call only."""
        b, c, _ = x.shape
        dev = x.device
        new, lp = x, 0
        if prefix is not None and state.next_order == 0:
            lp = prefix.shape[1]
            new = torch.cat([prefix, x], dim=1)
        o = state.next_order
        meta = _meta(b, torch.arange(o + lp, o + lp + c, device=dev), torch.full((b, c), t, dtype=torch.long, device=dev),
                     torch.zeros(b, c, dtype=torch.bool, device=dev), c, False)
        pos = torch.full((b, c), t, dtype=torch.long, device=dev)
        if lp:
            pmeta = _meta(b, torch.arange(o, o + lp, device=dev), torch.zeros(b, lp, dtype=torch.long, device=dev),
                          torch.zeros(b, lp, dtype=torch.bool, device=dev), c, True)
            meta = pmeta.cat(meta)
            pos = torch.cat([torch.zeros(b, lp, dtype=torch.long, device=dev), pos], dim=1)
        state.next_order = o + lp + c
        # new tokens among themselves: the full rule; cached keys: one visibility per key, since
        # every new query sits at step t (and the cache was trimmed to what step t can see)
        mask = attention_mask(meta, meta, self.memory_steps, self.window_steps)
        cached = state.caches[0].meta
        if cached is not None:
            vis = cached_key_visibility(cached, t, self.memory_steps, self.window_steps)
            mask = torch.cat([vis[:, None, None, :].expand(-1, 1, mask.shape[2], -1), mask], dim=-1)
        rope = rope_angles(pos, self.d_head, self.rope_base)
        for blk, cache in zip(self.blocks, state.caches):
            new = blk(new, rope=rope, mask=mask, cache=cache, meta=meta)
        for cache in state.caches:
            cache.trim(t + 1, self.memory_steps, self.window_steps)
        return new[:, lp:]
