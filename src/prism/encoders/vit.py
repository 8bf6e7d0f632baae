"""A small Vision Transformer patch encoder (pre-norm blocks, fixed 2-D sin-cos positions).

Images are cut into square patches, each patch is linearly embedded, a few transformer
blocks mix them, and the patch grid is average-pooled to the requested token grid when the
two differ. The same module is the encoder of the masked autoencoder (``prism.encoders.mae``):
``encode_patches`` runs on any subset of patch indices, which is what MAE needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .grid import token_grid


@dataclass
class ViTConfig:
    image_size: int = 128
    patch_size: int = 16
    dim: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    num_tokens: int = 16          # output tokens (patch grid pooled to this grid)
    feature_dim: int | None = None  # output width; None: dim (no projection)

    def __post_init__(self) -> None:
        for name in ("image_size", "patch_size", "dim", "depth", "heads", "num_tokens"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"ViTConfig.{name} must be a positive integer, got {v!r}")
        if self.image_size % self.patch_size:
            raise ValueError(f"ViTConfig.image_size ({self.image_size}) must be a multiple of "
                             f"patch_size ({self.patch_size})")
        if self.dim % self.heads or (self.dim // 4) * 4 != self.dim:
            raise ValueError(f"ViTConfig.dim ({self.dim}) must be divisible by heads ({self.heads}) and by 4")
        rows, cols = token_grid(self.num_tokens)
        if rows > self.grid or cols > self.grid:
            raise ValueError(f"ViTConfig.num_tokens={self.num_tokens} needs a {rows}x{cols} grid but the image has "
                             f"only {self.grid}x{self.grid} patches; use a smaller patch_size or fewer tokens")
        if self.feature_dim is not None and self.feature_dim < 1:
            raise ValueError(f"ViTConfig.feature_dim must be positive or None, got {self.feature_dim!r}")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid ** 2

    @property
    def out_dim(self) -> int:
        return self.feature_dim or self.dim


def sincos_positions(grid: int, dim: int) -> Tensor:
    """(grid*grid, dim) fixed 2-D sine-cosine position codes (half the channels per axis)."""
    ys, xs = torch.meshgrid(torch.arange(grid, dtype=torch.float64), torch.arange(grid, dtype=torch.float64),
                            indexing="ij")
    quarter = dim // 4
    freq = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float64) / quarter))
    parts = []
    for coord in (ys.reshape(-1), xs.reshape(-1)):
        angle = coord[:, None] * freq[None]
        parts += [angle.sin(), angle.cos()]
    return torch.cat(parts, dim=1).float()


class TransformerBlock(nn.Module):
    """Pre-norm self-attention + MLP block (bidirectional: all patches see each other)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        z = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
        x = x + self.out(z)
        return x + self.mlp(self.norm2(x))


def patchify(images: Tensor, patch: int) -> Tensor:
    """(N, C, H, W) -> (N, num_patches, patch*patch*C), patches in row-major order."""
    n, c, h, w = images.shape
    x = images.reshape(n, c, h // patch, patch, w // patch, patch)
    return x.permute(0, 2, 4, 3, 5, 1).reshape(n, (h // patch) * (w // patch), patch * patch * c)


class ViTEncoder(nn.Module):
    """float images (N, 3, H, W) in [0, 1] -> tokens (N, num_tokens, out_dim)."""

    def __init__(self, cfg: ViTConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ViTConfig()
        self.patch_embed = nn.Linear(cfg.patch_size * cfg.patch_size * 3, cfg.dim)
        self.register_buffer("pos_embed", sincos_positions(cfg.grid, cfg.dim), persistent=False)
        self.blocks = nn.ModuleList(TransformerBlock(cfg.dim, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.dim)
        self.out_grid = token_grid(cfg.num_tokens)
        self.proj = nn.Linear(cfg.dim, cfg.feature_dim) if cfg.feature_dim not in (None, cfg.dim) else nn.Identity()

    def _check(self, images: Tensor) -> None:
        s = self.cfg.image_size
        if images.dim() != 4 or tuple(images.shape[1:]) != (3, s, s):
            raise ValueError(f"ViTEncoder expects images (N, 3, {s}, {s}), got {tuple(images.shape)}; "
                             f"build it with image_size matching the camera resolution")

    def encode_patches(self, patches: Tensor, index: Tensor | None = None) -> Tensor:
        """patches (N, P, p*p*3) (pixels in [0,1]) at patch indices ``index`` (N, P) -> (N, P, dim)."""
        pos = self.pos_embed if index is None else self.pos_embed[index]
        x = self.patch_embed(patches - 0.5) + pos
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)

    def forward(self, images: Tensor) -> Tensor:
        self._check(images)
        x = self.encode_patches(patchify(images, self.cfg.patch_size))  # (N, grid*grid, dim)
        g = self.cfg.grid
        if self.out_grid != (g, g):
            x = x.transpose(1, 2).reshape(x.shape[0], -1, g, g)
            x = F.adaptive_avg_pool2d(x, self.out_grid).flatten(2).transpose(1, 2)
        return self.proj(x)


def default_patch_size(image_size: int, num_tokens: int) -> int:
    """Patches of the token grid's size when the grid is square and divides the image (cheapest
    end-to-end ViT: one patch per token); otherwise 16 px (or the largest divisor below it)."""
    rows, cols = token_grid(num_tokens)
    if rows == cols and image_size % rows == 0 and image_size // rows <= 32:
        return image_size // rows
    for p in range(min(16, image_size), 0, -1):
        if image_size % p == 0 and (image_size // p) >= cols:
            return p
    return 1

