"""Recurrent baselines: history lives in a fixed-size hidden state.

lstm   robomimic's BC-RNN: each step pooled into one vector, a multi-layer LSTM over steps.
mamba  the same with Mamba selective state-space layers (pure PyTorch ``mambapy``: a
       parallel scan for windows, its ``step`` mode for streaming).

Memory budget: a recurrent state cannot forget a chosen step, so it ignores n at test time.
``memory_steps`` is the training window length (what the sampler cuts); streaming carries
the state over the whole episode since ``reset``, and ``select_action`` equals the model's
own sequential forward (``predict_action_chunk``) over the whole history at every t.
Windows that start with padded steps are run left-aligned (:mod:`prism.nn.left_align`), so a
window's first real step starts from the zero state, as streaming does after ``reset``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..nn.left_align import run_left_aligned
from ..nn.step_encoder import StepEncoder
from .base import Policy
from .registry import register_policy
from .step_pooled import StepPooledConfig, positive_int


def _nbytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors if t is not None)


@dataclass
class LstmConfig(StepPooledConfig):
    """lstm_hidden: LSTM width (default sized for parameter parity with PRISM); layers = n_layers - local_layers."""

    lstm_hidden: int = 176

    def __post_init__(self) -> None:
        super().__post_init__()
        positive_int(self, "lstm_hidden")


class LstmPolicy(Policy):
    config_class = LstmConfig

    def __init__(self, config: LstmConfig, name: str | None = None):
        super().__init__(config, name or "lstm")
        cfg = config
        self.step_encoder = StepEncoder(cfg.d_model, cfg.n_heads, cfg.local_layers, **cfg.block_kwargs())
        self.lstm = nn.LSTM(cfg.d_model, cfg.lstm_hidden, num_layers=cfg.memory_layers, batch_first=True,
                            dropout=cfg.dropout if cfg.memory_layers > 1 else 0.0)
        self.out = nn.Linear(cfg.lstm_hidden, cfg.d_model)

    def encode(self, tokens: Tensor, prefix: Tensor | None, timestep: Tensor, step_pad: Tensor) -> Tensor:
        emb = self.step_encoder(tokens, prefix)
        hidden = run_left_aligned(lambda e: self.lstm(e)[0], emb, step_pad)
        return emb + self.out(hidden)  # residual: the current step reaches the head directly

    def init_memory(self, batch_size: int) -> dict[str, Any]:
        return {"hc": None}

    def encode_step(self, tokens: Tensor, prefix: Tensor | None, t: int, memory: dict[str, Any]) -> Tensor:
        emb = self.step_encoder(tokens, prefix)
        hidden, memory["hc"] = self.lstm(emb[:, None], memory["hc"])
        return emb + self.out(hidden[:, 0])

    def memory_nbytes(self, memory: dict[str, Any]) -> int:
        return 0 if memory["hc"] is None else _nbytes(memory["hc"])


@dataclass
class MambaPolicyConfig(StepPooledConfig):
    """Mamba layers = n_layers - local_layers, each with inner width mamba_expand * d_model.

    mamba_expand  inner expansion E (default sized for parameter parity with PRISM)
    mamba_d_state SSM state size N per channel
    mamba_d_conv  width of the causal depthwise convolution
    """

    mamba_expand: int = 4
    mamba_d_state: int = 16
    mamba_d_conv: int = 4

    def __post_init__(self) -> None:
        super().__post_init__()
        positive_int(self, "mamba_expand", "mamba_d_state", "mamba_d_conv")


class MambaPolicy(Policy):
    config_class = MambaPolicyConfig

    def __init__(self, config: MambaPolicyConfig, name: str | None = None):
        super().__init__(config, name or "mamba")
        from mambapy.mamba import Mamba, MambaConfig

        cfg = config
        self.step_encoder = StepEncoder(cfg.d_model, cfg.n_heads, cfg.local_layers, **cfg.block_kwargs())
        self.mamba = Mamba(MambaConfig(d_model=cfg.d_model, n_layers=cfg.memory_layers, d_state=cfg.mamba_d_state,
                                       expand_factor=cfg.mamba_expand, d_conv=cfg.mamba_d_conv))

    def encode(self, tokens: Tensor, prefix: Tensor | None, timestep: Tensor, step_pad: Tensor) -> Tensor:
        emb = self.step_encoder(tokens, prefix)
        return run_left_aligned(self.mamba, emb, step_pad)  # mambapy blocks are residual already

    def init_memory(self, batch_size: int) -> dict[str, Any]:
        cfg = self.config
        dev = self.tokenizer.state_proj.weight.device
        inner = cfg.mamba_expand * cfg.d_model
        # per layer: (SSM state h, or None before the first step; the last d_conv-1 conv inputs)
        return {"caches": [(None, torch.zeros(batch_size, inner, cfg.mamba_d_conv - 1, device=dev))
                           for _ in range(cfg.memory_layers)]}

    def encode_step(self, tokens: Tensor, prefix: Tensor | None, t: int, memory: dict[str, Any]) -> Tensor:
        emb = self.step_encoder(tokens, prefix)
        out, memory["caches"] = self.mamba.step(emb, memory["caches"])
        return out

    def memory_nbytes(self, memory: dict[str, Any]) -> int:
        return sum(_nbytes(c) for c in memory["caches"])


register_policy("lstm", LstmPolicy, "BC-RNN: each step pooled to one vector, LSTM over steps (state ignores n)")
register_policy("mamba", MambaPolicy, "Mamba (mambapy) over pooled steps; parallel scan to train, step mode to stream")
