"""The shared config of every baseline that keeps one pooled vector per step in memory.

n_layers counts the whole backbone, as for PRISM: ``local_layers`` blocks of the per-step
encoder (:class:`prism.nn.step_encoder.StepEncoder`), the rest is the memory model.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..config import ConfigError, PolicyConfig


@dataclass
class StepPooledConfig(PolicyConfig):
    """local_layers: gated blocks over one step's tokens before attention pooling (counted in n_layers)."""

    local_layers: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.local_layers, int) or isinstance(self.local_layers, bool) or self.local_layers < 0:
            raise ConfigError(f"local_layers must be an integer >= 0, got {self.local_layers!r}")
        if self.memory_layers < 1:
            raise ConfigError(f"n_layers ({self.n_layers}) must exceed local_layers ({self.local_layers}) "
                              f"to leave at least one memory layer; raise n_layers or lower local_layers")

    @property
    def memory_layers(self) -> int:
        """Layers of the memory model (recurrent layers, Transformer-XL layers, ...)."""
        return self.n_layers - self.local_layers

    def block_kwargs(self) -> dict:
        return dict(gate=self.gate, ffn_mult=self.ffn_mult, dropout=self.dropout,
                    logit_scale=self.attn_logit_scale, token_drop=self.attn_token_drop)


def positive_int(cfg: PolicyConfig, *names: str) -> None:
    for name in names:
        v = getattr(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"{name} must be a positive integer, got {v!r}")
