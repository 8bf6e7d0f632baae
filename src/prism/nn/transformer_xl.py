"""Transformer-XL over one embedding per step, with segment-level recurrence.

A window of T steps is cut into segments of ``segment_steps`` (S). Each layer's queries in a
segment attend causally to the segment so far and to a memory: the layer inputs of the last
``memory_steps`` (M) steps before the segment, held without gradient (stop-gradient, as in
the paper). After a segment, the memory becomes the last M steps of [memory, segment].
Streaming keeps exactly those steps' keys/values per layer and appends the new step's, so
stepping equals the segment-recurrent forward over the whole history (same segment
boundaries, counted from the first step). A query thus sees between M+1 and M+S steps.

``gated=True`` is GTrXL (Parisotto et al., 2019): pre-norm ("identity map reordering") with
GRU gating layers in place of both residual sums, initialised near the identity.
``gated=False`` is TrXL-I: the same pre-norm layers with plain residuals.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .blocks import SwiGLU
from .gru_gate import GRUGate
from .relative_attention import RelativeAttention


class TrxlLayer(nn.Module):
    def __init__(self, d_model: int, n_heads: int, *, gated: bool, gate: str = "none", ffn_mult: float = 8 / 3,
                 dropout: float = 0.0, logit_scale: float = 1.0, token_drop: float = 0.0, gru_bias: float = 2.0):
        super().__init__()
        self.gated = gated
        self.norm_attn = nn.RMSNorm(d_model)
        self.attn = RelativeAttention(d_model, n_heads, gate=gate, logit_scale=logit_scale, token_drop=token_drop)
        self.norm_ffn = nn.RMSNorm(d_model)
        self.ffn = SwiGLU(d_model, ffn_mult, dropout)
        self.drop = nn.Dropout(dropout)
        if gated:
            self.gate_attn = GRUGate(d_model, gru_bias)
            self.gate_ffn = GRUGate(d_model, gru_bias)

    def keys_values(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return self.attn.keys_values(self.norm_attn(x))

    def forward(self, x: Tensor, past_k: Tensor | None, past_v: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """x (B, L, d) new steps; past keys/values (B, H, P, Dh) or None -> (out, new k, new v)."""
        h = self.norm_attn(x)
        k_new, v_new = self.attn.keys_values(h)
        k = k_new if past_k is None else torch.cat([past_k, k_new], dim=2)
        v = v_new if past_v is None else torch.cat([past_v, v_new], dim=2)
        y = self.drop(self.attn(h, k, v))
        if self.gated:
            x = self.gate_attn(x, F.relu(y))
            x = self.gate_ffn(x, F.relu(self.ffn(self.norm_ffn(x))))
        else:
            x = x + y
            x = x + self.ffn(self.norm_ffn(x))
        return x, k_new, v_new


@dataclass
class TrxlState:
    """Per layer: keys/values of the visible past steps (memory + current segment so far)."""

    keys: list[Tensor | None] = field(default_factory=list)
    values: list[Tensor | None] = field(default_factory=list)
    t: int = 0

    @property
    def nbytes(self) -> int:
        return sum(x.numel() * x.element_size() for x in self.keys + self.values if x is not None)

    @property
    def num_steps(self) -> int:
        return 0 if not self.keys or self.keys[0] is None else self.keys[0].shape[2]


class TransformerXL(nn.Module):
    def __init__(self, n_layers: int, d_model: int, n_heads: int, segment_steps: int, memory_steps: int,
                 **layer_kwargs):
        super().__init__()
        self.layers = nn.ModuleList(TrxlLayer(d_model, n_heads, **layer_kwargs) for _ in range(n_layers))
        self.segment_steps, self.memory_steps = segment_steps, memory_steps

    def forward(self, x: Tensor) -> Tensor:
        """x (B, T, d) one embedding per step, segments counted from step 0 -> (B, T, d)."""
        mems: list[Tensor | None] = [None] * len(self.layers)
        outs = []
        for start in range(0, x.shape[1], self.segment_steps):
            h = x[:, start:start + self.segment_steps]
            for i, layer in enumerate(self.layers):
                mem = mems[i]
                if mem is None:
                    past_k = past_v = None
                else:  # memory keys are recomputed from the stop-gradient inputs, so W_k, W_v still learn
                    past_k, past_v = layer.keys_values(mem)
                out, _, _ = layer(h, past_k, past_v)
                joined = h.detach() if mem is None else torch.cat([mem, h.detach()], dim=1)
                mems[i] = joined[:, -self.memory_steps:]
                h = out
            outs.append(h)
        return torch.cat(outs, dim=1)

    def new_state(self) -> TrxlState:
        return TrxlState([None] * len(self.layers), [None] * len(self.layers))

    def step(self, x: Tensor, state: TrxlState) -> Tensor:
        """x (B, d): the next step -> (B, d); updates ``state`` in place."""
        h = x[:, None]
        for i, layer in enumerate(self.layers):
            out, k, v = layer(h, state.keys[i], state.values[i])
            state.keys[i] = k if state.keys[i] is None else torch.cat([state.keys[i], k], dim=2)
            state.values[i] = v if state.values[i] is None else torch.cat([state.values[i], v], dim=2)
            h = out
        state.t += 1
        if state.t % self.segment_steps == 0:  # segment done: it becomes memory, trimmed to M steps
            state.keys = [k[:, :, -self.memory_steps:] for k in state.keys]
            state.values = [v[:, :, -self.memory_steps:] for v in state.values]
        return h[:, 0]
