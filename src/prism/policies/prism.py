"""PRISM: gated attention + hierarchical local/global memory, and its two flat comparisons.

backbone="prism"
    per step:  k_tot tokens -> local blocks (within the step) -> resampler -> c compressed
               tokens (summary tokens [+ the previous-action token])
    over time: global causal blocks over the compressed tokens of the last n steps
    back:      the step's global output, pooled, is broadcast to its k_tot local tokens and
               added (residual skip); fusion blocks mix it in; the head reads the last token.
    Streaming caches only the c compressed tokens per step and global layer.
backbone="full"    one flat causal transformer over every token of every step in memory.
backbone="hybrid"  the same, with Longformer-style attention: a sliding window of
                   ``window_steps`` steps plus one global token per step (its last token).

Memory budget n: the step at time t attends to steps t-n+1 .. t in every temporal layer
(a banded causal mask). Streaming keeps exactly those steps in the KV cache (a rolling
window), so ``select_action`` equals ``predict_action_chunk`` on the whole history at every
t, also beyond n. As in sliding-window language models, a step's cached upper-layer keys were
computed when it saw its own last n steps, so the receptive field grows with depth; the
*state* held is bounded by n steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from ..config import ConfigError, PolicyConfig
from ..nn.blocks import Block
from ..nn.resampler import Resampler
from ..nn.temporal import CausalStack, StackState
from .base import Policy
from .registry import register_policy

BACKBONES = ("prism", "full", "hybrid")


@dataclass
class PrismConfig(PolicyConfig):
    """PRISM-specific fields (see :class:`PolicyConfig` for the shared ones).

    backbone          "prism" (hierarchical), "full" (flat causal), "hybrid" (window + global)
    local_layers      blocks of the local (per-step) encoder, counted in n_layers
    fusion_layers     per-step blocks after the global output is broadcast back, counted in n_layers
    summary_tokens    resampler queries per step
    keep_action_token keep the previous-action token uncompressed next to the summaries
    compression       if set, the compression factor m; summary_tokens is derived from it
    window_steps      sliding-window length (steps) of the hybrid backbone
    resampler_ffn     SwiGLU multiplier after the resampler's cross-attention (0 = none)
    checkpoint_local  recompute the per-step (local, resampler, fusion) stages in the backward
                      pass instead of storing their inner activations (only each stage's output
                      is kept), at the price of one extra forward of those stages
    checkpoint_steps  with checkpoint_local, steps recomputed at once: the stages are independent
                      across steps, so the backward holds the inner activations of this many steps
                      only (a few MiB) instead of every step of the window
    """

    backbone: str = "prism"
    local_layers: int = 1
    fusion_layers: int = 1
    summary_tokens: int = 1
    keep_action_token: bool = True
    compression: float | None = None
    window_steps: int = 8
    resampler_ffn: float = 0.0
    checkpoint_local: bool = False
    checkpoint_steps: int = 64

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.backbone not in BACKBONES:
            raise ConfigError(f"backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.compression is not None:
            if self.compression < 1:
                raise ConfigError(f"compression must be >= 1, got {self.compression}")
            kept = max(1, round(self.tokens_per_step / self.compression))
            self.summary_tokens = max(1, kept - int(self.keep_action_token))
        if not isinstance(self.checkpoint_steps, int) or self.checkpoint_steps < 1:
            raise ConfigError(f"checkpoint_steps must be an integer >= 1, got {self.checkpoint_steps!r}")
        for name in ("local_layers", "fusion_layers"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ConfigError(f"{name} must be an integer >= 0, got {v!r}")
        if self.summary_tokens < 1:
            raise ConfigError(f"summary_tokens must be >= 1, got {self.summary_tokens}")
        if self.backbone == "prism" and self.global_layers < 1:
            raise ConfigError(f"n_layers ({self.n_layers}) must exceed local_layers + fusion_layers "
                              f"({self.local_layers} + {self.fusion_layers}) to leave a global layer")
        if self.window_steps < 1:
            raise ConfigError(f"window_steps must be >= 1, got {self.window_steps}")

    @property
    def global_layers(self) -> int:
        return self.n_layers - self.local_layers - self.fusion_layers

    @property
    def compressed_tokens(self) -> int:
        return self.summary_tokens + int(self.keep_action_token)

    @property
    def compression_factor(self) -> float:
        """m = k_tot / tokens kept per step in memory."""
        return self.tokens_per_step / self.compressed_tokens


@dataclass
class PrismMemory:
    stack: StackState


class PrismPolicy(Policy):
    config_class = PrismConfig

    def __init__(self, config: PrismConfig, name: str | None = None):
        super().__init__(config, name or "prism")
        cfg = config
        blk = dict(gate=cfg.gate, ffn_mult=cfg.ffn_mult, dropout=cfg.dropout,
                   logit_scale=cfg.attn_logit_scale, token_drop=cfg.attn_token_drop)
        if cfg.backbone == "prism":
            self.local = nn.ModuleList(Block(cfg.d_model, cfg.n_heads, **blk) for _ in range(cfg.local_layers))
            self.resampler = Resampler(cfg.d_model, cfg.n_heads, cfg.summary_tokens, cfg.resampler_ffn)
            self.temporal = CausalStack(cfg.global_layers, cfg.d_model, cfg.n_heads, cfg.memory_steps, **blk)
            self.broadcast = nn.Linear(cfg.d_model, cfg.d_model)
            self.fusion = nn.ModuleList(Block(cfg.d_model, cfg.n_heads, **blk) for _ in range(cfg.fusion_layers))
        else:
            window = cfg.window_steps if cfg.backbone == "hybrid" else None
            self.temporal = CausalStack(cfg.n_layers, cfg.d_model, cfg.n_heads, cfg.memory_steps,
                                        window_steps=window, **blk)

    # ------------------------------------------------------------------ PRISM stages -------
    def _compress(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        """tokens (N, k, d) -> (local tokens (N, k, d), compressed (N, c, d))."""
        for blk in self.local:
            tokens = blk(tokens)
        comp = self.resampler(tokens)
        if self.config.keep_action_token:
            comp = torch.cat([comp, tokens[:, -1:]], dim=1)
        return tokens, comp

    def _fuse(self, local: Tensor, global_out: Tensor) -> Tensor:
        """Broadcast the step's global output to its local tokens; return the last token."""
        x = local + self.broadcast(global_out.mean(dim=1, keepdim=True))
        if not len(self.fusion):
            return x[:, -1]
        for blk in self.fusion[:-1]:
            x = blk(x)
        # the head reads only the last token, so the last block computes only its row
        return self.fusion[-1].forward_last(x)[:, 0]

    # ------------------------------------------------------------------ backbone API -------
    def encode(self, tokens: Tensor, prefix: Tensor | None, timestep: Tensor, step_pad: Tensor) -> Tensor:
        b, t, k, d = tokens.shape
        if self.config.backbone != "prism":
            return self.temporal(tokens, prefix, timestep, step_pad)[:, :, -1]
        flat = tokens.reshape(b * t, k, d)
        if self.config.checkpoint_local and torch.is_grad_enabled():
            # keep only each stage's outputs; the blocks' inner activations are recomputed in
            # the backward, checkpoint_steps steps at a time (the per-step stages do not mix steps)
            k_steps = self.config.checkpoint_steps
            parts = [checkpoint(self._compress, x, use_reentrant=False) for x in flat.split(k_steps)]
            comp = torch.cat([p[1] for p in parts])
            glob = self.temporal(comp.reshape(b, t, -1, d), prefix, timestep, step_pad).reshape(b * t, -1, d)
            out = torch.cat([checkpoint(self._fuse, p[0], g, use_reentrant=False)
                             for p, g in zip(parts, glob.split(k_steps))])
            return out.reshape(b, t, d)
        local, comp = self._compress(flat)
        glob = self.temporal(comp.reshape(b, t, -1, d), prefix, timestep, step_pad)
        return self._fuse(local, glob.reshape(b * t, -1, d)).reshape(b, t, d)

    def init_memory(self, batch_size: int) -> PrismMemory:
        return PrismMemory(self.temporal.new_state())

    def encode_step(self, tokens: Tensor, prefix: Tensor | None, t: int, memory: PrismMemory) -> Tensor:
        if self.config.backbone != "prism":
            return self.temporal.step(tokens, prefix, t, memory.stack)[:, -1]
        local, comp = self._compress(tokens)
        glob = self.temporal.step(comp, prefix, t, memory.stack)
        return self._fuse(local, glob)

    def memory_nbytes(self, memory: PrismMemory) -> int:
        return memory.stack.nbytes

    def cached_tokens(self) -> int:
        """Tokens per layer currently in the KV cache (streaming)."""
        return 0 if self._memory is None else self._memory.stack.num_tokens


register_policy("prism", PrismPolicy, "PRISM: gated attention, local encoder + resampler, global memory")
register_policy("prism-nomem", PrismPolicy, "PRISM with memory budget n=1 (sees only the current step)",
                memory_steps=1)
register_policy("full", PrismPolicy, "flat causal transformer over every token of every step", backbone="full")
register_policy("hybrid", PrismPolicy, "sliding-window attention + one global token per step (Longformer style)",
                backbone="hybrid")
