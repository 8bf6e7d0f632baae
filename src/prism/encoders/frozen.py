"""Frozen visual encoders: pixels -> tokens, computed once (feature cache) and at evaluation.

``load_frozen_encoder(encoder_id)`` returns a :class:`FrozenEncoder`. Encoder ids:

``patch<K>`` / ``patch<K>x<P>`` (e.g. ``patch16``, ``patch4``, ``patch4x8``; K a square number)
    Parameter-free: the image is split into a sqrt(K) x sqrt(K) grid of patches and each patch
    is average-pooled to P x P pixels (default 4) and flattened -> K tokens of D = 3 P^2 (RGB in
    [-0.5, 0.5]). Deterministic, no weights, any image size; a strong cheap baseline for 128x128
    renders and the recommended encoder for small CPU runs. A larger P sharpens the image at the
    same token count, so the policy's attention costs the same (only its input projection grows).
``cnn-random`` / ``cnn-random-<seed>``
    The small CNN of ``prism.encoders.cnn`` (K = 16, D = 64), randomly initialised with a fixed
    seed (default 0) and frozen: a "random features" baseline.
``vit-mae:<folder>``
    The ViT encoder written by ``prism pretrain-encoder`` into ``<folder>`` (``config.json`` +
    ``encoder.safetensors``). K and D come from its config; images must have its image size.
``resnet18:<file>``
    A ResNet-18 trunk loaded from a local torchvision / timm state dict (``.pth``/``.pt`` read
    with ``weights_only=True``, or ``.safetensors``); ImageNet normalisation, the layer4 map
    average-pooled to a 4x4 grid -> K = 16 tokens of D = 512.

Every encoder has a ``fingerprint``: the id plus a hash of its weights file (built-in encoders:
a code version), so a feature cache built before the weights changed is detected as stale even
when the id is the same.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .grid import token_grid
from .ids import CNN_RANDOM_ID, ENCODER_KINDS, PATCH_ID, EncoderIdError, encoder_kind  # noqa: F401 (re-exported)
from .weights import WeightsError, file_sha256, load_into, load_state_dict_file

# Bump when a built-in encoder's computation changes, so caches built by older code become stale.
BUILTIN_CODE_VERSION = 1
PATCH_POOL = 4  # default pixels per patch side after pooling (D = 3 * pool**2)


class FrozenEncoder:
    """Base: validation, batching, no-grad. Subclasses implement ``_encode`` on float (n,3,H,W) in [0,1]."""

    def __init__(self, encoder_id: str, num_tokens: int, feature_dim: int, fingerprint: str | None = None,
                 device: str | torch.device = "cpu", batch_size: int = 256):
        self.id = encoder_id
        self.num_tokens = num_tokens
        self.feature_dim = feature_dim
        self.fingerprint = fingerprint or encoder_id
        self.device = torch.device(device)
        self.batch_size = batch_size

    def _encode(self, images: Tensor) -> Tensor:
        raise NotImplementedError

    def to(self, device: str | torch.device) -> "FrozenEncoder":
        self.device = torch.device(device)
        return self

    @torch.no_grad()
    def encode(self, images: np.ndarray | Tensor) -> Tensor:
        """uint8 images (N, H, W, 3) -> float32 tokens (N, num_tokens, feature_dim) on CPU."""
        x = torch.as_tensor(np.ascontiguousarray(images)) if isinstance(images, np.ndarray) else images
        if x.dtype != torch.uint8 or x.dim() != 4 or x.shape[-1] != 3:
            raise ValueError(f"encoder {self.id!r} expects uint8 images (N, H, W, 3), got "
                             f"{str(x.dtype).replace('torch.', '')} {tuple(x.shape)}")
        out = []
        for i in range(0, x.shape[0], self.batch_size):
            chunk = x[i:i + self.batch_size].to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
            out.append(self._encode(chunk).float().cpu())
        if not out:
            return torch.zeros(0, self.num_tokens, self.feature_dim)
        return torch.cat(out)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(id={self.id!r}, K={self.num_tokens}, D={self.feature_dim})"


class PatchPoolEncoder(FrozenEncoder):
    """Parameter-free: average-pool each patch of a square grid to pool x pool pixels (default PATCH_POOL)."""

    def __init__(self, encoder_id: str, num_tokens: int, pool: int = PATCH_POOL, **kw):
        rows, _ = token_grid(num_tokens)  # square K and P >= 1: checked with the id (ids.encoder_kind)
        super().__init__(encoder_id, num_tokens, 3 * pool ** 2, **kw)
        self.grid, self.pool = rows, pool

    def _encode(self, images: Tensor) -> Tensor:
        g, p = self.grid, self.pool
        return pooled_image_to_tokens(F.adaptive_avg_pool2d(images, (g * p, g * p)) - 0.5, g)


def pooled_image_to_tokens(image: Tensor, grid: int) -> Tensor:
    """The ``patch`` token layout: a pooled image (..., 3, g*p, g*p) cut into g x g patches, row by
    row, each flattened as (y, x, rgb) -> (..., g*g, p*p*3)."""
    *lead, _, h, _ = image.shape
    p = h // grid
    x = image.reshape(*lead, 3, grid, p, grid, p)
    x = x.permute(*range(len(lead)), -4, -2, -3, -1, -5)           # (..., row, col, y, x, rgb)
    return x.reshape(*lead, grid * grid, p * p * 3)


def tokens_to_pooled_image(tokens: Tensor) -> Tensor:
    """The inverse of :func:`pooled_image_to_tokens`: (..., g*g, p*p*3) -> (..., 3, g*p, g*p)."""
    *lead, k, d = tokens.shape
    g, p = round(k ** 0.5), round((d // 3) ** 0.5)
    if g * g != k or 3 * p * p != d:
        raise ValueError(f"features of shape {tuple(tokens.shape)} are not a patch encoder's "
                         "(g*g tokens of 3*p*p values): random shift applies to patch<K> / patch<K>x<P> features only")
    n = len(lead)
    x = tokens.reshape(*lead, g, g, p, p, 3)                       # (..., row, col, y, x, rgb)
    return x.permute(*range(n), n + 4, n, n + 2, n + 1, n + 3).reshape(*lead, 3, g * p, g * p)


class ModuleEncoder(FrozenEncoder):
    """A frozen nn.Module (eval mode, no grad) with an input transform."""

    def __init__(self, encoder_id: str, module: nn.Module, num_tokens: int, feature_dim: int,
                 mean: tuple[float, ...] | None = None, std: tuple[float, ...] | None = None,
                 image_size: int | None = None, **kw):
        super().__init__(encoder_id, num_tokens, feature_dim, **kw)
        self.module = module.eval().requires_grad_(False)
        self.image_size = image_size
        self.mean = None if mean is None else torch.tensor(mean).view(1, 3, 1, 1)
        self.std = None if std is None else torch.tensor(std).view(1, 3, 1, 1)

    def to(self, device: str | torch.device) -> "ModuleEncoder":
        super().to(device)
        self.module.to(self.device)
        return self

    def _encode(self, images: Tensor) -> Tensor:
        if self.image_size is not None and tuple(images.shape[-2:]) != (self.image_size, self.image_size):
            raise ValueError(f"encoder {self.id!r} was trained on {self.image_size}x{self.image_size} images, got "
                             f"{images.shape[-2]}x{images.shape[-1]}; collect/render at that size or retrain it")
        if self.mean is not None:
            images = (images - self.mean.to(images.device)) / self.std.to(images.device)
        return self.module(images)


class _ResNetTokens(nn.Module):
    def __init__(self, trunk: nn.Module, grid: tuple[int, int]):
        super().__init__()
        self.trunk, self.grid = trunk, grid

    def forward(self, x: Tensor) -> Tensor:
        return F.adaptive_avg_pool2d(self.trunk(x), self.grid).flatten(2).transpose(1, 2)


# ----------------------------------------------------------------------------- ids ----------
def _split(encoder_id: str) -> tuple[str, str]:
    encoder_kind(encoder_id)  # a clear error for a malformed or unknown id
    kind, _, arg = encoder_id.partition(":")
    return kind, arg


def _mae_files(folder: str, encoder_id: str) -> tuple[Path, Path]:
    root = Path(folder).expanduser()
    cfg, weights = root / "config.json", root / "encoder.safetensors"
    if not cfg.is_file() or not weights.is_file():
        raise EncoderIdError(f"encoder id {encoder_id!r}: {root} is not a folder written by `prism pretrain-encoder` "
                             f"(needs config.json and encoder.safetensors)")
    return cfg, weights


def encoder_fingerprint(encoder_id: str) -> str:
    """The id plus a hash of its weights (cheap: no model is built)."""
    kind, arg = _split(encoder_id)
    if kind == "vit-mae":
        cfg, weights = _mae_files(arg, encoder_id)
        return f"{encoder_id}#{file_sha256(weights)[:16]}"
    if kind == "resnet18":
        if not Path(arg).expanduser().is_file():
            raise EncoderIdError(f"encoder id {encoder_id!r}: weights file {arg} not found")
        return f"{encoder_id}#{file_sha256(Path(arg).expanduser())[:16]}"
    return f"{encoder_id}#code-v{BUILTIN_CODE_VERSION}"


def sanitize_encoder_id(encoder_id: str) -> str:
    """A file-name-safe form of the id; ids with paths get a short hash so they never collide."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", encoder_id).strip("_")[:64]
    if safe != encoder_id:
        safe += "-" + hashlib.sha1(encoder_id.encode()).hexdigest()[:8]
    return safe


def load_frozen_encoder(encoder_id: str, device: str | torch.device = "cpu", batch_size: int = 256) -> FrozenEncoder:
    """Build the frozen encoder named by ``encoder_id`` (see the module docstring for the ids)."""
    kind, arg = _split(encoder_id)
    kw = dict(device=device, batch_size=batch_size)
    m = PATCH_ID.fullmatch(encoder_id)
    if m:
        return PatchPoolEncoder(encoder_id, int(m.group(1)), int(m.group(2) or PATCH_POOL),
                                fingerprint=encoder_fingerprint(encoder_id), **kw).to(device)
    m = CNN_RANDOM_ID.fullmatch(encoder_id)
    if m:
        from .cnn import CNNConfig, ConvTokenEncoder

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(m.group(1) or 0))
            module = ConvTokenEncoder(CNNConfig(num_tokens=16, feature_dim=64))
        return ModuleEncoder(encoder_id, module, 16, 64, fingerprint=encoder_fingerprint(encoder_id), **kw).to(device)
    if kind == "vit-mae":
        from .vit import ViTConfig, ViTEncoder

        cfg_file, weights = _mae_files(arg, encoder_id)
        meta = json.loads(cfg_file.read_text())
        try:
            vcfg = ViTConfig(**meta["vit"])
        except (KeyError, TypeError, ValueError) as e:
            raise EncoderIdError(f"{cfg_file} has no valid 'vit' config ({e}); re-run `prism pretrain-encoder`") from e
        module = ViTEncoder(vcfg)
        from safetensors.torch import load_file

        load_into(module, load_file(str(weights)), str(weights))
        return ModuleEncoder(encoder_id, module, vcfg.num_tokens, vcfg.out_dim, image_size=vcfg.image_size,
                             fingerprint=encoder_fingerprint(encoder_id), **kw).to(device)
    if kind == "resnet18":
        from .resnet import IMAGENET_MEAN, IMAGENET_STD, ResNet18Trunk

        trunk = ResNet18Trunk()
        try:
            load_into(trunk, load_state_dict_file(Path(arg).expanduser()), arg, ignore_prefixes=("fc.",))
        except WeightsError as e:
            raise EncoderIdError(f"encoder id {encoder_id!r}: {e}") from e
        module = _ResNetTokens(trunk, (4, 4))
        return ModuleEncoder(encoder_id, module, 16, ResNet18Trunk.out_channels, mean=IMAGENET_MEAN,
                             std=IMAGENET_STD, fingerprint=encoder_fingerprint(encoder_id), **kw).to(device)
    raise AssertionError(f"encoder_kind accepts {encoder_id!r} but no builder here handles it")
