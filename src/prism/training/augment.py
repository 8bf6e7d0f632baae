"""The paper's training augmentations, applied to a collated batch in place of its tensors.

- proprio noise: ``observation.state += N(0, std)`` (raw units, before the policy normalises)
- brightness / contrast: on ``observation.images.*`` (pixels). One draw per window and camera,
  so the frames of a window stay consistent, as one episode filmed under one lighting.
- random shift (``shift``, a fraction of the image side): the image translated by up to that
  fraction in x and y, edges replicated, one draw per window and camera (a camera nudged for a
  whole episode), the low-data remedy of DrQ and robomimic's crops. On pixels, and on cached
  features of the parameter-free ``patch`` encoders, whose tokens are a pooled image: the tokens
  are put back together into that small image, shifted by the same fraction with bilinear
  interpolation (sub-pixel there), and split again.
Other cached features (``observation.features.*`` of learned encoders) were encoded before
training, so only the proprio noise applies to them.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ..encoders.frozen import pooled_image_to_tokens, tokens_to_pooled_image
from ..run_config import AugmentConfig


def _uniform(shape: tuple[int, ...], low: float, high: float, gen: torch.Generator, like: Tensor) -> Tensor:
    u = torch.rand(shape, generator=gen, dtype=torch.float32)
    return (low + (high - low) * u).to(like.device)


def shift_images(x: Tensor, shifts: Tensor) -> Tensor:
    """``x`` (B, T, C, H, W) translated by ``shifts`` (B, 2) = (dx, dy) in fractions of the image
    side (positive: content moves right / down), bilinear, edges replicated; one shift per window."""
    b, t, c, h, w = x.shape
    theta = torch.zeros(b, 2, 3, dtype=x.dtype, device=x.device)
    theta[:, 0, 0] = theta[:, 1, 1] = 1.0
    theta[:, :, 2] = -2.0 * shifts.to(x)     # grid coords span 2 per image side; sample from the opposite side
    theta = theta.repeat_interleave(t, dim=0)
    flat = x.reshape(b * t, c, h, w)
    grid = F.affine_grid(theta, list(flat.shape), align_corners=False)
    return F.grid_sample(flat, grid, mode="bilinear", padding_mode="border", align_corners=False).reshape(x.shape)


def _draw_shifts(n: int, max_shift: float, gen: torch.Generator) -> Tensor:
    return (torch.rand((n, 2), generator=gen, dtype=torch.float32) * 2.0 - 1.0) * max_shift


def augment_batch(batch: dict[str, Any], cfg: AugmentConfig, gen: torch.Generator) -> dict[str, Any]:
    """Returns a new dict; ``gen`` is a CPU generator whose state the checkpoint saves."""
    out = dict(batch)
    if cfg.proprio_noise_std > 0 and isinstance(out.get("observation.state"), Tensor):
        state = out["observation.state"]
        noise = torch.randn(state.shape, generator=gen, dtype=torch.float32).to(state.device)
        out["observation.state"] = state + cfg.proprio_noise_std * noise.to(state.dtype)
    if cfg.shift > 0:
        for key in sorted(k for k in out if k.startswith("observation.features.")):
            feats = out[key]
            if isinstance(feats, Tensor) and feats.dim() == 4:
                image = tokens_to_pooled_image(feats.float())
                moved = shift_images(image, _draw_shifts(feats.shape[0], cfg.shift, gen))
                out[key] = pooled_image_to_tokens(moved, round(feats.shape[2] ** 0.5)).to(feats.dtype)
    if cfg.brightness is None and cfg.contrast is None and cfg.shift == 0:
        return out
    for key in sorted(k for k in out if k.startswith("observation.images.")):
        img = out[key]
        if not isinstance(img, Tensor) or img.dim() < 4:
            continue
        x = img.float() / 255.0 if not torch.is_floating_point(img) else img.float()
        per_window = (x.shape[0],) + (1,) * (x.dim() - 1)
        if cfg.contrast is not None:
            c = _uniform(per_window, *cfg.contrast, gen, x)
            mean = x.mean(dim=(-3, -2, -1), keepdim=True)
            x = (x - mean) * c + mean
        if cfg.brightness is not None:
            x = x + _uniform(per_window, *cfg.brightness, gen, x)
        if cfg.shift > 0 and x.dim() == 5:
            x = shift_images(x, _draw_shifts(x.shape[0], cfg.shift, gen))
        out[key] = x.clamp(0.0, 1.0)
    return out
