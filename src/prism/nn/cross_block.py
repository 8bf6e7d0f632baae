"""A query stream reading a memory: RMSNorm -> gated cross-attention -> residual, RMSNorm -> SwiGLU -> residual.

Used where the current observation attends to a memory of past steps (SMT's decoder,
SAM2Act's memory attention). Keys carry their timestep as the rotary position, so a query
scores memory by age; visibility follows :func:`prism.nn.attention.attention_mask`, the same
rule in a window and in streaming (where the memory's keys/values sit in a
:class:`prism.nn.attention.KVCache`).
"""

from __future__ import annotations

from torch import Tensor, nn

from .attention import Attention, KVCache, TokenMeta
from .blocks import SwiGLU


class CrossBlock(nn.Module):
    def __init__(self, d_model: int, n_heads: int, *, gate: str = "mlp", ffn_mult: float = 8 / 3,
                 dropout: float = 0.0, logit_scale: float = 1.0, token_drop: float = 0.0, ffn: bool = True):
        super().__init__()
        self.norm_q = nn.RMSNorm(d_model)
        self.norm_kv = nn.RMSNorm(d_model)
        self.attn = Attention(d_model, n_heads, gate=gate, logit_scale=logit_scale, token_drop=token_drop)
        self.norm_ffn = nn.RMSNorm(d_model) if ffn else None
        self.ffn = SwiGLU(d_model, ffn_mult, dropout) if ffn else None
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, memory: Tensor, *, rope_q, rope_k, mask: Tensor,
                cache: KVCache | None = None, meta: TokenMeta | None = None) -> Tensor:
        """x (B, Lq, d) queries; memory (B, Lm, d) new memory tokens (appended to ``cache`` if given)."""
        x = x + self.drop(self.attn(self.norm_q(x), context=self.norm_kv(memory), rope_q=rope_q, rope_k=rope_k,
                                    mask=mask, cache=cache, meta=meta))
        return x if self.ffn is None else x + self.ffn(self.norm_ffn(x))
