"""The paper's training augmentations, applied to a collated batch in place of its tensors.

- proprio noise: ``observation.state += N(0, std)`` (raw units, before the policy normalises)
- brightness / contrast: on ``observation.images.*`` (pixels). One draw per window and camera,
  so the frames of a window stay consistent, as one episode filmed under one lighting.
With cached features (``observation.features.*``) the images were encoded before training, so
only the proprio noise applies.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..run_config import AugmentConfig


def _uniform(shape: tuple[int, ...], low: float, high: float, gen: torch.Generator, like: Tensor) -> Tensor:
    u = torch.rand(shape, generator=gen, dtype=torch.float32)
    return (low + (high - low) * u).to(like.device)


def augment_batch(batch: dict[str, Any], cfg: AugmentConfig, gen: torch.Generator) -> dict[str, Any]:
    """Returns a new dict; ``gen`` is a CPU generator whose state the checkpoint saves."""
    out = dict(batch)
    if cfg.proprio_noise_std > 0 and isinstance(out.get("observation.state"), Tensor):
        state = out["observation.state"]
        noise = torch.randn(state.shape, generator=gen, dtype=torch.float32).to(state.device)
        out["observation.state"] = state + cfg.proprio_noise_std * noise.to(state.dtype)
    if cfg.brightness is None and cfg.contrast is None:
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
        out[key] = x.clamp(0.0, 1.0)
    return out
