"""``sam2act``: a SAM2Act++-style memory of where the task's objects were.

SAM2Act (Fang et al., 2025) keeps a memory bank of past frames' encoded predictions and lets
the current observation attend to it ("memory attention"). This baseline keeps the memory
that matters for manipulation in its most explicit form: the normalised pixel coordinates
of M task objects at every past step. Per step:

    local stream   [prefix, M coordinate tokens of now, the step's k_tot tokens]
    each layer     a gated block over the local stream (self-attention + FFN), then gated
                   cross-attention from the local stream to the memory bank: the
                   coordinate tokens of steps t-n+1 .. t (timestep as rotary position)
    feature        the last token (the previous-action token), like PRISM

Where the coordinates come from: ``observation.object_coords`` (B, T, M, 2), u and v in
[0, 1] in the agent-view image (u right, v down), optional
``observation.object_coords_is_pad`` (B, T, M) for objects not detected or out of view.
They are **privileged**: in ReMemBench they are the task objects' world positions from
``info["privileged"]`` projected with the agent-view camera's intrinsics/extrinsics (the
data pipeline writes them as ``obs/object_coords`` when collecting demos, the evaluator
computes them per step); with real data a detector/tracker supplies them. No other
architecture reads them, so sam2act is an upper bound on what knowing "where things were"
buys, not a like-for-like competitor. Streaming obs carry the same key per step, (B, M, 2).

Memory budget: the bank holds the last n steps' coordinate tokens (banded mask in a window =
rolling per-layer KV cache in streaming), so ``select_action`` equals
``predict_action_chunk`` on the whole history at every t.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch
from torch import Tensor, nn

from ..nn.attention import KVCache, TokenMeta, attention_mask, rope_angles
from ..nn.blocks import Block
from ..nn.coordinate_embedding import CoordinateEmbedding
from ..nn.cross_block import CrossBlock
from .base import BatchError, Policy, _get, _get_mask
from .registry import register_policy
from .step_pooled import positive_int
from ..config import PolicyConfig

COORDS_KEY = "observation.object_coords"
COORDS_PAD_KEY = "observation.object_coords_is_pad"


@dataclass
class Sam2ActConfig(PolicyConfig):
    """num_objects: M tracked objects; coord_frequencies: Fourier octaves of the coordinate embedding.

    n_layers blocks over the local stream, each followed by memory cross-attention.
    """

    num_objects: int = 4
    coord_frequencies: int = 8

    def __post_init__(self) -> None:
        super().__post_init__()
        positive_int(self, "num_objects", "coord_frequencies")


class Sam2ActPolicy(Policy):
    config_class = Sam2ActConfig

    def __init__(self, config: Sam2ActConfig, name: str | None = None):
        super().__init__(config, name or "sam2act")
        cfg = config
        blk = dict(gate=cfg.gate, ffn_mult=cfg.ffn_mult, dropout=cfg.dropout, logit_scale=cfg.attn_logit_scale,
                   token_drop=cfg.attn_token_drop)
        self.coords = CoordinateEmbedding(cfg.d_model, cfg.num_objects, cfg.coord_frequencies)
        self.local = nn.ModuleList(Block(cfg.d_model, cfg.n_heads, **blk) for _ in range(cfg.n_layers))
        # cross-attention without its own FFN: the next layer's block mixes what it read
        self.memory_attention = nn.ModuleList(CrossBlock(cfg.d_model, cfg.n_heads, ffn=False, **blk)
                                              for _ in range(cfg.n_layers))
        self.d_head = cfg.d_model // cfg.n_heads
        self._coord_tokens: Tensor | None = None
        self._coord_missing: Tensor | None = None

    def extra_observation_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-step shapes of the observation keys this policy needs beyond the shared ones."""
        return {COORDS_KEY: (self.config.num_objects, 2)}

    # the coordinates ride along with the shared inputs: both the window and the streaming path
    # validate observations in _step_inputs, so reading them there covers both
    def _step_inputs(self, batch: Mapping[str, Any], lead: tuple[int, ...]):
        out = super()._step_inputs(batch, lead)
        m = self.config.num_objects
        if COORDS_KEY not in batch:
            raise BatchError(f"missing key '{COORDS_KEY}' (expected shape {(*lead, m, 2)}): sam2act needs the "
                             "normalised pixel coordinates of the task objects at every step (privileged state "
                             "projected into the agent-view camera, or a detector); see prism.policies.sam2act")
        coords = _get(batch, COORDS_KEY, (*lead, m, 2))
        missing = _get_mask(batch, COORDS_PAD_KEY, (*lead, m), coords.device)
        self._coord_tokens = self.coords(coords, missing)
        self._coord_missing = missing
        return out

    def _take_coords(self) -> tuple[Tensor, Tensor]:
        if self._coord_tokens is None:
            raise RuntimeError("sam2act backbone called without coordinates; go through forward / "
                               "predict_action_chunk / select_action")
        out = (self._coord_tokens, self._coord_missing)
        self._coord_tokens = self._coord_missing = None
        return out

    def _local_stream(self, tokens: Tensor, coords: Tensor, prefix: Tensor | None) -> Tensor:
        parts = [coords, tokens]  # coordinates first: the last token stays the previous-action token
        if prefix is not None:
            parts.insert(0, prefix)
        return torch.cat(parts, dim=1)

    def encode(self, tokens: Tensor, prefix: Tensor | None, timestep: Tensor, step_pad: Tensor) -> Tensor:
        coords, missing = self._take_coords()                                   # (B, T, M, d), (B, T, M)
        b, t, k, d = tokens.shape
        m = coords.shape[2]
        pre = None if prefix is None else prefix.repeat_interleave(t, dim=0)
        x = self._local_stream(tokens.reshape(b * t, k, d), coords.reshape(b * t, m, d), pre)
        lx = x.shape[1]
        bank = coords.reshape(b, t * m, d)
        k_step = timestep.repeat_interleave(m, dim=1)
        kmeta = _meta(k_step, step_pad.repeat_interleave(m, dim=1) | missing.reshape(b, t * m))
        q_step = timestep.repeat_interleave(lx, dim=1)
        qmeta = _meta(q_step, step_pad.repeat_interleave(lx, dim=1))
        mask = attention_mask(qmeta, kmeta, self.config.memory_steps)
        rope_q, rope_k = rope_angles(q_step, self.d_head), rope_angles(k_step, self.d_head)
        for blk, mem in zip(self.local, self.memory_attention):
            x = blk(x)
            x = mem(x.reshape(b, t * lx, d), bank, rope_q=rope_q, rope_k=rope_k, mask=mask).reshape(b * t, lx, d)
        return x[:, -1].reshape(b, t, d)

    def init_memory(self, batch_size: int) -> list[KVCache]:
        return [KVCache() for _ in self.memory_attention]

    def encode_step(self, tokens: Tensor, prefix: Tensor | None, t: int, memory: list[KVCache]) -> Tensor:
        coords, missing = self._take_coords()                                   # (B, M, d), (B, M)
        b, m = missing.shape
        x = self._local_stream(tokens, coords, prefix)
        dev = x.device
        qmeta = _meta(torch.full((b, x.shape[1]), t, dtype=torch.long, device=dev),
                      torch.zeros(b, x.shape[1], dtype=torch.bool, device=dev))
        new = _meta(torch.full((b, m), t, dtype=torch.long, device=dev), missing)
        kmeta = new if memory[0].meta is None else memory[0].meta.cat(new)
        mask = attention_mask(qmeta, kmeta, self.config.memory_steps)
        rope_q, rope_k = rope_angles(qmeta.step, self.d_head), rope_angles(new.step, self.d_head)
        for blk, mem, cache in zip(self.local, self.memory_attention, memory):
            x = mem(blk(x), coords, rope_q=rope_q, rope_k=rope_k, mask=mask, cache=cache, meta=new)
        for cache in memory:
            cache.trim(t + 1, self.config.memory_steps)
        return x[:, -1]

    def memory_nbytes(self, memory: list[KVCache]) -> int:
        return sum(c.nbytes for c in memory)


def _meta(step: Tensor, is_pad: Tensor) -> TokenMeta:
    """Tokens ordered by their step: a query sees memory of its own and earlier steps."""
    false = torch.zeros_like(is_pad)
    return TokenMeta(step, step, false, is_pad, false)


# three layers (block + memory cross-attention each) keep the parameter count near PRISM's
register_policy("sam2act", Sam2ActPolicy,
                "SAM2Act++-style memory of past object pixel coordinates (privileged), attended by the current step",
                n_layers=3)
