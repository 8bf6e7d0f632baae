"""``smt``: Scene Memory Transformer (Fang et al., 2019) over pooled steps.

Each step is pooled into one embedding (:class:`prism.nn.step_encoder.StepEncoder`); the
memory holds the embeddings of the last n steps. A memory encoder (self-attention over the
memory) and a decoder (the current observation's embedding cross-attends to the encoded
memory) produce the feature the action head reads.

Departure from the paper, for trainability on long windows: SMT re-encodes the whole memory
non-causally at every step (O(n^2) per step, O(T n^2) per training window); here the memory
encoder is causal with the memory budget n, so an encoded memory entry never changes once
written, a window trains in one pass and streaming caches the encoder's and the decoder's
keys/values (n entries per layer). Memory budget: steps t-n+1 .. t are visible at step t
(banded mask in a window = rolling cache in streaming), so ``select_action`` equals
``predict_action_chunk`` on the whole history at every t.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..config import ConfigError
from ..nn.attention import KVCache, TokenMeta, attention_mask, rope_angles
from ..nn.cross_block import CrossBlock
from ..nn.step_encoder import StepEncoder
from ..nn.temporal import CausalStack
from .base import Policy
from .registry import register_policy
from .step_pooled import StepPooledConfig


@dataclass
class SmtConfig(StepPooledConfig):
    """encoder_layers: memory-encoder layers; decoder layers = n_layers - local_layers - encoder_layers."""

    encoder_layers: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.encoder_layers, int) or self.encoder_layers < 1:
            raise ConfigError(f"encoder_layers must be an integer >= 1, got {self.encoder_layers!r}")
        if self.decoder_layers < 1:
            raise ConfigError(f"n_layers ({self.n_layers}) must exceed local_layers + encoder_layers "
                              f"({self.local_layers} + {self.encoder_layers}) to leave a decoder layer")

    @property
    def decoder_layers(self) -> int:
        return self.n_layers - self.local_layers - self.encoder_layers


def step_meta(step: Tensor, is_pad: Tensor) -> TokenMeta:
    """One token per step: its order is its step, so the mask rule compares steps."""
    false = torch.zeros_like(is_pad)
    return TokenMeta(step, step, false, is_pad, false)


class SmtPolicy(Policy):
    config_class = SmtConfig

    def __init__(self, config: SmtConfig, name: str | None = None):
        super().__init__(config, name or "smt")
        cfg = config
        blk = cfg.block_kwargs()
        self.step_encoder = StepEncoder(cfg.d_model, cfg.n_heads, cfg.local_layers, **blk)
        self.memory_encoder = CausalStack(cfg.encoder_layers, cfg.d_model, cfg.n_heads, cfg.memory_steps, **blk)
        self.decoder = nn.ModuleList(CrossBlock(cfg.d_model, cfg.n_heads, **blk) for _ in range(cfg.decoder_layers))
        self.d_head = cfg.d_model // cfg.n_heads

    def encode(self, tokens: Tensor, prefix: Tensor | None, timestep: Tensor, step_pad: Tensor) -> Tensor:
        emb = self.step_encoder(tokens, prefix)                                    # (B, T, d)
        memory = self.memory_encoder(emb[:, :, None], None, timestep, step_pad)[:, :, 0]
        meta = step_meta(timestep, step_pad)
        mask = attention_mask(meta, meta, self.config.memory_steps)
        rope = rope_angles(timestep, self.d_head)
        x = emb
        for blk in self.decoder:
            x = blk(x, memory, rope_q=rope, rope_k=rope, mask=mask)
        return x

    def init_memory(self, batch_size: int) -> dict[str, Any]:
        return {"encoder": self.memory_encoder.new_state(), "decoder": [KVCache() for _ in self.decoder]}

    def encode_step(self, tokens: Tensor, prefix: Tensor | None, t: int, memory: dict[str, Any]) -> Tensor:
        b = tokens.shape[0]
        emb = self.step_encoder(tokens, prefix)[:, None]                           # (B, 1, d)
        entry = self.memory_encoder.step(emb, None, t, memory["encoder"])
        step = torch.full((b, 1), t, dtype=torch.long, device=emb.device)
        meta = step_meta(step, torch.zeros(b, 1, dtype=torch.bool, device=emb.device))
        caches = memory["decoder"]
        kmeta = meta if caches[0].meta is None else caches[0].meta.cat(meta)
        mask = attention_mask(meta, kmeta, self.config.memory_steps)
        rope = rope_angles(step, self.d_head)
        x = emb
        for blk, cache in zip(self.decoder, caches):
            x = blk(x, entry, rope_q=rope, rope_k=rope, mask=mask, cache=cache, meta=meta)
        for cache in caches:
            cache.trim(t + 1, self.config.memory_steps)
        return x[:, 0]

    def memory_nbytes(self, memory: dict[str, Any]) -> int:
        return memory["encoder"].nbytes + sum(c.nbytes for c in memory["decoder"])


register_policy("smt", SmtPolicy, "Scene Memory Transformer: pooled step memory, current step attends to it")
