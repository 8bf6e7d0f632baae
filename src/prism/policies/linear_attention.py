"""``linear``: a flat causal transformer over every token of every step, with linear attention.

The same token sequence as the ``full`` baseline ([prefix, step 0 tokens, step 1 tokens, ...],
token-causal), but each layer's memory is a running sum of size d_head^2 per head, constant
in the history length. There are no attention logits, so ``attn_logit_scale`` and the
``sink`` gate do not apply and are rejected; there are no positions either: order comes from
causality alone, as in Katharopoulos et al.

Memory budget: a running sum cannot drop old steps, so the state ignores n at test time
(``memory_steps`` is the training window). Streaming equals the model's own forward over the
whole history at every t.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..config import ConfigError, PolicyConfig
from ..nn.linear_attention import LinearAttentionBlock
from .base import Policy
from .registry import register_policy


@dataclass
class LinearAttentionConfig(PolicyConfig):
    def __post_init__(self) -> None:
        super().__post_init__()
        if self.gate == "sink":
            raise ConfigError("gate='sink' does not apply to policy 'linear' (linear attention has no softmax "
                              "to sink into); use gate 'mlp', 'linear', 'blind' or 'none'")
        if self.attn_logit_scale != 1.0:
            raise ConfigError(f"attn_logit_scale={self.attn_logit_scale} does not apply to policy 'linear' "
                              "(linear attention has no logits); leave it at 1.0")


class LinearAttentionPolicy(Policy):
    config_class = LinearAttentionConfig

    def __init__(self, config: LinearAttentionConfig, name: str | None = None):
        super().__init__(config, name or "linear")
        cfg = config
        self.blocks = nn.ModuleList(
            LinearAttentionBlock(cfg.d_model, cfg.n_heads, gate=cfg.gate, ffn_mult=cfg.ffn_mult, dropout=cfg.dropout,
                                 token_drop=cfg.attn_token_drop) for _ in range(cfg.n_layers))

    def _run(self, seq: Tensor, valid: Tensor, states: list | None) -> tuple[Tensor, list]:
        new_states = []
        for i, blk in enumerate(self.blocks):
            seq, st = blk(seq, valid, None if states is None else states[i])
            new_states.append(st)
        return seq, new_states

    def encode(self, tokens: Tensor, prefix: Tensor | None, timestep: Tensor, step_pad: Tensor) -> Tensor:
        b, t, k, d = tokens.shape
        seq = tokens.reshape(b, t * k, d)
        valid = (~step_pad).repeat_interleave(k, dim=1)
        lp = 0
        if prefix is not None:
            lp = prefix.shape[1]
            seq = torch.cat([prefix, seq], dim=1)
            valid = torch.cat([torch.ones(b, lp, dtype=torch.bool, device=seq.device), valid], dim=1)
        out, _ = self._run(seq, valid, None)
        return out[:, lp:].reshape(b, t, k, d)[:, :, -1]

    def init_memory(self, batch_size: int) -> dict[str, Any]:
        return {"states": None}

    def encode_step(self, tokens: Tensor, prefix: Tensor | None, t: int, memory: dict[str, Any]) -> Tensor:
        seq = tokens
        if memory["states"] is None and prefix is not None:
            seq = torch.cat([prefix, tokens], dim=1)  # the instruction enters the state once, first
        valid = torch.ones(seq.shape[:2], dtype=torch.bool, device=seq.device)
        out, memory["states"] = self._run(seq, valid, memory["states"])
        return out[:, -1]

    def memory_nbytes(self, memory: dict[str, Any]) -> int:
        return 0 if memory["states"] is None else sum(s.nbytes for s in memory["states"])


register_policy("linear", LinearAttentionPolicy,
                "flat causal transformer with linear attention (Katharopoulos); constant-size running state")
