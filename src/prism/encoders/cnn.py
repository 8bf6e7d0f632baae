"""A small convolutional image encoder that emits a grid of visual tokens.

Four stride-2 conv stages (GroupNorm + GELU) downsample by 16, an adaptive average pool
tiles the feature map into the token grid (so any image size works), and a 1x1 conv sets
the token width. Cheap enough to train end to end on a CPU at 128x128.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from .grid import token_grid


@dataclass
class CNNConfig:
    num_tokens: int = 16
    feature_dim: int = 64
    width: int = 32        # channels of the first stage; doubled at stages 2 and 3
    in_channels: int = 3

    def __post_init__(self) -> None:
        for name in ("num_tokens", "feature_dim", "width", "in_channels"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"CNNConfig.{name} must be a positive integer, got {v!r}")


def _stage(cin: int, cout: int) -> nn.Sequential:
    groups = 8 if cout % 8 == 0 else 1
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(groups, cout), nn.GELU())


class ConvTokenEncoder(nn.Module):
    """float images (N, 3, H, W) in [0, 1] -> tokens (N, num_tokens, feature_dim)."""

    def __init__(self, cfg: CNNConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or CNNConfig()
        w = cfg.width
        self.trunk = nn.Sequential(_stage(cfg.in_channels, w), _stage(w, 2 * w), _stage(2 * w, 4 * w),
                                   _stage(4 * w, 4 * w))
        self.pool = nn.AdaptiveAvgPool2d(token_grid(cfg.num_tokens))
        self.proj = nn.Conv2d(4 * w, cfg.feature_dim, 1)

    def forward(self, images: Tensor) -> Tensor:
        if images.dim() != 4 or images.shape[1] != self.cfg.in_channels:
            raise ValueError(f"ConvTokenEncoder expects images (N, {self.cfg.in_channels}, H, W), "
                             f"got {tuple(images.shape)}")
        x = self.proj(self.pool(self.trunk(images - 0.5)))
        return x.flatten(2).transpose(1, 2)  # (N, K, D), tokens in row-major grid order
