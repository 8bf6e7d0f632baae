"""Segment-level recurrent transformers over pooled steps: ``trxl`` and ``gtrxl``.

Each step's tokens are pooled into one embedding (:class:`prism.nn.step_encoder.StepEncoder`,
the same local stage as the other pooled baselines); a Transformer-XL with relative
positions runs over the step embeddings with segment recurrence
(:mod:`prism.nn.transformer_xl`). ``gtrxl`` replaces the residual sums with GRU gating
layers initialised near the identity.

Memory budget: ``memory_steps`` (n) is Transformer-XL's memory length M: each layer caches
the last n steps before the current segment of ``segment_steps`` (S) steps, so a query sees
n+1 .. n+S steps. Streaming equals the model's own segment-recurrent forward over the whole
history (segments counted from the first step after ``reset``), at every t, also beyond n.
Windows with start padding are run left-aligned, so segments start at the first real step.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from ..config import ConfigError
from ..nn.left_align import run_left_aligned
from ..nn.step_encoder import StepEncoder
from ..nn.transformer_xl import TransformerXL, TrxlState
from .base import Policy
from .registry import register_policy
from .step_pooled import StepPooledConfig, positive_int


@dataclass
class TrxlConfig(StepPooledConfig):
    """Transformer-XL layers = n_layers - local_layers.

    segment_steps  steps per segment S (the training unit of the recurrence)
    gated          GTrXL's GRU gating instead of residual sums
    gru_bias       initial update-gate bias b_g (> 0: layers start near the identity)
    """

    segment_steps: int = 16
    gated: bool = False
    gru_bias: float = 2.0

    def __post_init__(self) -> None:
        super().__post_init__()
        positive_int(self, "segment_steps")
        if self.gate == "sink":
            raise ConfigError("gate='sink' does not apply to the Transformer-XL memory layers; use gate "
                              "'mlp', 'linear', 'blind' or 'none'")
        if not isinstance(self.gated, bool):
            raise ConfigError(f"gated must be True or False, got {self.gated!r}")


class TrxlPolicy(Policy):
    config_class = TrxlConfig

    def __init__(self, config: TrxlConfig, name: str | None = None):
        super().__init__(config, name or ("gtrxl" if config.gated else "trxl"))
        cfg = config
        self.step_encoder = StepEncoder(cfg.d_model, cfg.n_heads, cfg.local_layers, **cfg.block_kwargs())
        self.trxl = TransformerXL(cfg.memory_layers, cfg.d_model, cfg.n_heads, cfg.segment_steps, cfg.memory_steps,
                                  gated=cfg.gated, gate=cfg.gate, ffn_mult=cfg.ffn_mult, dropout=cfg.dropout,
                                  logit_scale=cfg.attn_logit_scale, token_drop=cfg.attn_token_drop,
                                  gru_bias=cfg.gru_bias)

    def encode(self, tokens: Tensor, prefix: Tensor | None, timestep: Tensor, step_pad: Tensor) -> Tensor:
        return run_left_aligned(self.trxl, self.step_encoder(tokens, prefix), step_pad)

    def init_memory(self, batch_size: int) -> TrxlState:
        return self.trxl.new_state()

    def encode_step(self, tokens: Tensor, prefix: Tensor | None, t: int, memory: TrxlState) -> Tensor:
        return self.trxl.step(self.step_encoder(tokens, prefix), memory)

    def memory_nbytes(self, memory: TrxlState) -> int:
        return memory.nbytes


register_policy("trxl", TrxlPolicy, "Transformer-XL over pooled steps: segment recurrence, relative positions")
# GTrXL's GRU gates are its gating: no extra attention output gate, and a 2-layer memory with a
# narrower FFN keep its parameter count within 10% of PRISM's.
register_policy("gtrxl", TrxlPolicy, "GTrXL: Transformer-XL with GRU gating layers initialised near the identity",
                gated=True, gate="none", n_layers=3, ffn_mult=2.0)
