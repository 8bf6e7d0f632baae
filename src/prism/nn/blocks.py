"""LLaMA-style transformer block: RMSNorm -> gated attention -> residual, RMSNorm -> SwiGLU -> residual."""

from __future__ import annotations

from torch import Tensor, nn
import torch.nn.functional as F

from .attention import Attention, KVCache, TokenMeta


class SwiGLU(nn.Module):
    def __init__(self, d_model: int, mult: float = 8 / 3, dropout: float = 0.0):
        super().__init__()
        hidden = int(round(d_model * mult / 8)) * 8
        self.w_in = nn.Linear(d_model, 2 * hidden, bias=False)
        self.w_out = nn.Linear(hidden, d_model, bias=False)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        a, b = self.w_in(x).chunk(2, dim=-1)
        return self.drop(self.w_out(F.silu(a) * b))


class Block(nn.Module):
    def __init__(self, d_model: int, n_heads: int, *, gate: str = "mlp", ffn_mult: float = 8 / 3,
                 dropout: float = 0.0, logit_scale: float = 1.0, token_drop: float = 0.0):
        super().__init__()
        self.norm_attn = nn.RMSNorm(d_model)
        self.attn = Attention(d_model, n_heads, gate=gate, logit_scale=logit_scale, token_drop=token_drop)
        self.norm_ffn = nn.RMSNorm(d_model)
        self.ffn = SwiGLU(d_model, ffn_mult, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, *, rope=None, mask: Tensor | None = None, is_causal: bool = False,
                cache: KVCache | None = None, meta: TokenMeta | None = None) -> Tensor:
        h = self.norm_attn(x)
        x = x + self.drop(self.attn(h, rope_q=rope, rope_k=rope, mask=mask, is_causal=is_causal,
                                    cache=cache, meta=meta))
        return x + self.ffn(self.norm_ffn(x))

    def forward_last(self, x: Tensor) -> Tensor:
        """The block's output for the last token only, attending (unmasked) over all of x: equal to
        ``forward(x)[:, -1:]`` at a fraction of the activations when only that token is read."""
        h = self.norm_attn(x)
        y = x[:, -1:] + self.drop(self.attn(h[:, -1:], context=h))
        return y + self.ffn(self.norm_ffn(y))
