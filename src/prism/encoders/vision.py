"""Trainable vision encoders the policy builds itself (``PolicyConfig.vision_encoder``).

``build_vision_encoder("cnn" | "vit", image_size, num_tokens, feature_dim)`` returns a module
mapping float images (N, 3, H, W) in [0, 1] to tokens (N, num_tokens, feature_dim), trained end
to end with the policy. Frozen, pre-computed encoders live in ``prism.encoders.frozen``.
"""

from __future__ import annotations

from torch import nn

from .cnn import CNNConfig, ConvTokenEncoder
from .vit import ViTConfig, ViTEncoder, default_patch_size

VISION_ENCODERS = ("cnn", "vit")


def build_vision_encoder(name: str, image_size: int, num_tokens: int, feature_dim: int,
                         cnn_width: int = 32) -> nn.Module:
    """``cnn_width``: channels of the CNN's first stage (the ViT ignores it)."""
    if name == "cnn":
        return ConvTokenEncoder(CNNConfig(num_tokens=num_tokens, feature_dim=feature_dim, width=cnn_width))
    if name == "vit":
        patch = default_patch_size(image_size, num_tokens)
        return ViTEncoder(ViTConfig(image_size=image_size, patch_size=patch, dim=128, depth=2, heads=4,
                                    num_tokens=num_tokens, feature_dim=feature_dim))
    raise ValueError(f"unknown vision encoder {name!r}; available: {', '.join(VISION_ENCODERS)}")
