"""Start padding for causal sequence models whose state has no notion of padding.

A recurrent model (LSTM, Mamba, Transformer-XL segments) fed a window that starts with
padded steps would carry those steps in its state, so its output would differ from
streaming, which starts at the first real step. Rolling each row so that its valid steps
come first makes the padded steps trail the real ones, where a causal model cannot see
them; rolling the output back restores the window's layout. Trailing padding (episode
ends) is untouched; padding in the middle of a window cannot be aligned and is rejected.
"""

from __future__ import annotations

import torch
from torch import Tensor


class PaddingLayoutError(ValueError):
    """Padded steps between valid steps of one window."""


def leading_pads(step_pad: Tensor) -> Tensor:
    """Number of leading padded steps per row (B,); rejects padding between valid steps."""
    b, t = step_pad.shape
    valid = ~step_pad
    any_valid = valid.any(dim=1)
    first = torch.where(any_valid, valid.float().argmax(dim=1), torch.full_like(any_valid, t, dtype=torch.long))
    last = torch.where(any_valid, t - 1 - valid.flip(1).float().argmax(dim=1), first - 1)
    n_valid = valid.sum(dim=1)
    holes = n_valid != (last - first + 1).clamp_min(0)
    if bool(holes.any()):
        rows = holes.nonzero().flatten().tolist()
        raise PaddingLayoutError(
            f"observation.state_is_pad marks padded steps between valid steps in row(s) {rows}; "
            "recurrent backbones accept padding only at the start or end of a window")
    return torch.where(any_valid, first, torch.zeros_like(first))


def roll_rows(x: Tensor, shift: Tensor, inverse: bool = False) -> Tensor:
    """x (B, T, ...): row b becomes x[b, (i + shift_b) % T] (or the inverse roll)."""
    b, t = x.shape[:2]
    idx = torch.arange(t, device=x.device)[None, :]
    idx = (idx - shift[:, None]) % t if inverse else (idx + shift[:, None]) % t
    idx = idx.reshape(b, t, *([1] * (x.dim() - 2))).expand_as(x)
    return torch.gather(x, 1, idx)


def run_left_aligned(fn, x: Tensor, step_pad: Tensor) -> Tensor:
    """Apply the causal map ``fn`` (B, T, ...) -> (B, T, ...) as if each row started at its first valid step."""
    if not bool(step_pad.any()):
        return fn(x)
    shift = leading_pads(step_pad)
    return roll_rows(fn(roll_rows(x, shift)), shift, inverse=True)
