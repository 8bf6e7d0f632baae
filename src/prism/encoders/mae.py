"""Masked-autoencoder pretraining of the ViT encoder on a dataset's camera frames.

    prism pretrain-encoder --dataset demos.hdf5 --out runs/mae [--steps 2000] [--mask-ratio 0.75]

The paper's recipe trains the policy on a *frozen* visual encoder. This command produces
one from your own frames: a ViT (``prism.encoders.vit``) learns to reconstruct randomly
masked image patches (He et al., MAE: encoder sees only the visible 25% of patches, a light
decoder fills in the rest, loss = MSE on the masked patches, per-patch normalised targets).
The folder it writes (``config.json`` + ``encoder.safetensors``) is the frozen encoder
``vit-mae:<folder>`` for ``prism cache-features`` and training.

Frames: up to ``--max-frames`` frames, evenly strided over every demo and camera, are held in
RAM as uint8 (20k frames of 128x128 = 1 GB); pass a smaller number on small machines.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn

from .vit import TransformerBlock, ViTConfig, ViTEncoder, patchify, sincos_positions


@dataclass
class MAEConfig:
    """Masked-autoencoder pretraining settings (encoder shape, decoder shape, optimisation)."""

    patch_size: int = 16
    dim: int = 128
    depth: int = 4
    heads: int = 4
    num_tokens: int = 16          # tokens the frozen encoder emits (patch grid pooled to this)
    decoder_dim: int = 64
    decoder_depth: int = 2
    decoder_heads: int = 4
    mask_ratio: float = 0.75
    norm_pix_loss: bool = True    # per-patch normalised targets (the MAE paper's better variant)
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup_steps: int = 100
    max_frames: int = 20000
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("patch_size", "dim", "depth", "heads", "num_tokens", "decoder_dim", "decoder_depth",
                     "decoder_heads", "steps", "batch_size", "max_frames"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"MAEConfig.{name} must be a positive integer, got {v!r}")
        if not 0.0 < self.mask_ratio < 1.0:
            raise ValueError(f"MAEConfig.mask_ratio must be in (0, 1), got {self.mask_ratio}")
        if self.lr <= 0 or self.weight_decay < 0 or self.warmup_steps < 0:
            raise ValueError(f"MAEConfig: lr must be > 0, weight_decay and warmup_steps >= 0 "
                             f"(got {self.lr}, {self.weight_decay}, {self.warmup_steps})")
        if self.decoder_dim % self.decoder_heads or self.decoder_dim % 4:
            raise ValueError(f"MAEConfig.decoder_dim ({self.decoder_dim}) must be divisible by decoder_heads "
                             f"({self.decoder_heads}) and by 4")

    def vit_config(self, image_size: int) -> ViTConfig:
        return ViTConfig(image_size=image_size, patch_size=self.patch_size, dim=self.dim, depth=self.depth,
                         heads=self.heads, num_tokens=self.num_tokens)


class MaskedAutoencoder(nn.Module):
    """ViT encoder on the visible patches + light transformer decoder predicting all pixels."""

    def __init__(self, cfg: MAEConfig, image_size: int):
        super().__init__()
        self.cfg = cfg
        self.encoder = ViTEncoder(cfg.vit_config(image_size))
        vc = self.encoder.cfg
        self.mask_token = nn.Parameter(torch.zeros(cfg.decoder_dim))
        nn.init.normal_(self.mask_token, std=0.02)
        self.decoder_embed = nn.Linear(vc.dim, cfg.decoder_dim)
        self.register_buffer("decoder_pos", sincos_positions(vc.grid, cfg.decoder_dim), persistent=False)
        self.decoder = nn.ModuleList(TransformerBlock(cfg.decoder_dim, cfg.decoder_heads)
                                     for _ in range(cfg.decoder_depth))
        self.decoder_norm = nn.LayerNorm(cfg.decoder_dim)
        self.decoder_pred = nn.Linear(cfg.decoder_dim, vc.patch_size ** 2 * 3)

    def forward(self, images: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """float images (N, 3, H, W) in [0,1] -> (loss on masked patches, predicted patches (N, P, p*p*3))."""
        self.encoder._check(images)
        patches = patchify(images, self.encoder.cfg.patch_size)
        n, p, _ = patches.shape
        keep = max(1, int(round(p * (1 - self.cfg.mask_ratio))))
        noise = torch.rand(n, p, generator=generator, device=images.device) if generator is not None \
            else torch.rand(n, p, device=images.device)
        order = noise.argsort(dim=1)
        visible, masked_idx = order[:, :keep], order[:, keep:]
        vis = torch.gather(patches, 1, visible[..., None].expand(-1, -1, patches.shape[-1]))
        latent = self.encoder.encode_patches(vis, visible)                      # (N, keep, dim)
        dec = self.mask_token.expand(n, p, -1).clone()
        dec = dec.scatter(1, visible[..., None].expand(-1, -1, dec.shape[-1]), self.decoder_embed(latent))
        dec = dec + self.decoder_pos
        for blk in self.decoder:
            dec = blk(dec)
        pred = self.decoder_pred(self.decoder_norm(dec))
        target = patches
        if self.cfg.norm_pix_loss:
            mean, var = target.mean(-1, keepdim=True), target.var(-1, keepdim=True)
            target = (target - mean) / (var + 1e-6).sqrt()
        err = ((pred - target) ** 2).mean(-1)                                   # (N, P)
        mask = torch.zeros(n, p, device=images.device).scatter(1, masked_idx, 1.0)
        return (err * mask).sum() / mask.sum(), pred


def _to_float(frames: np.ndarray) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)


@torch.no_grad()
def reconstruction_loss(model: MaskedAutoencoder, frames: np.ndarray, seed: int = 0, batch_size: int = 64) -> float:
    """Mean masked-patch loss over ``frames`` (uint8 (N,H,W,3)) with a fixed random mask (comparable)."""
    was_training = model.training
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    total, count = 0.0, 0
    for i in range(0, len(frames), batch_size):
        x = _to_float(frames[i:i + batch_size])
        loss, _ = model(x, generator=gen)
        total += float(loss) * len(x)
        count += len(x)
    model.train(was_training)
    return total / max(count, 1)


def pretrain_mae(frames: np.ndarray, cfg: MAEConfig, log: Callable[[str], None] | None = print,
                 log_every: int = 100) -> tuple[MaskedAutoencoder, list[dict]]:
    """Train an MAE on uint8 frames (N, H, W, 3) (square). Returns the model and the loss history."""
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[1] != frames.shape[2]:
        raise ValueError(f"MAE pretraining needs square uint8 frames (N, H, H, 3), got {frames.dtype} {frames.shape}")
    if len(frames) == 0:
        raise ValueError("MAE pretraining got no frames; the dataset has no camera images")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = MaskedAutoencoder(cfg, image_size=int(frames.shape[1]))
    decay = [p for n, p in model.named_parameters() if p.dim() >= 2]
    no_decay = [p for n, p in model.named_parameters() if p.dim() < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.95))

    def lr_at(step: int) -> float:
        if step < cfg.warmup_steps:
            return cfg.lr * (step + 1) / cfg.warmup_steps
        frac = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, frac)))

    history: list[dict] = []
    model.train()
    t0, running = time.time(), []
    for step in range(cfg.steps):
        idx = rng.integers(0, len(frames), size=min(cfg.batch_size, len(frames)))
        x = _to_float(frames[np.sort(idx)])
        for group in opt.param_groups:
            group["lr"] = lr_at(step)
        loss, _ = model(x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        running.append(float(loss.detach()))
        if (step + 1) % log_every == 0 or step + 1 == cfg.steps:
            entry = {"step": step + 1, "loss": float(np.mean(running)), "lr": lr_at(step),
                     "seconds": round(time.time() - t0, 1)}
            history.append(entry)
            running = []
            if log:
                log(f"[mae] step {entry['step']}/{cfg.steps} loss {entry['loss']:.4f} lr {entry['lr']:.2e}")
    return model, history


def save_encoder(model: MaskedAutoencoder, out_dir: str | Path, extra: dict | None = None) -> Path:
    """Write ``config.json``, ``encoder.safetensors`` (frozen encoder) and ``mae.safetensors`` (full MAE)."""
    from safetensors.torch import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, module in (("encoder.safetensors", model.encoder), ("mae.safetensors", model)):
        state = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}
        tmp = out / f".{name}.tmp-{os.getpid()}"
        save_file(state, str(tmp))
        os.replace(tmp, out / name)
    meta = {"vit": dataclasses.asdict(model.encoder.cfg), "mae": dataclasses.asdict(model.cfg),
            "encoder_id": f"vit-mae:{out}", **(extra or {})}
    tmp = out / f".config.json.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True))
    os.replace(tmp, out / "config.json")
    return out


def load_frames(paths: list[str], cameras: list[str] | None, max_frames: int) -> tuple[np.ndarray, list[dict]]:
    """Up to ``max_frames`` uint8 frames, evenly strided over every demo and camera of the files."""
    from ..data.hdf5 import DemoFile

    plan, sources = [], []
    for path in paths:
        with DemoFile(path) as f:
            cams = cameras or sorted(k[:-len("_image")] for k in f.obs_keys if k.endswith("_image"))
            missing = [c for c in cams if f"{c}_image" not in f.obs_keys]
            if missing:
                raise ValueError(f"{path}: no camera obs {[c + '_image' for c in missing]}; "
                                 f"image keys present: {[k for k in f.obs_keys if k.endswith('_image')]}")
            sources.append({"path": str(path), "content_hash": f.content_hash(), "cameras": cams})
            plan += [(path, demo, cam, f.num_samples(demo)) for demo in f.demo_keys for cam in cams]
    total = sum(n for *_, n in plan)
    if total == 0:
        raise ValueError(f"no camera frames in {paths}")
    stride = max(1, math.ceil(total / max_frames))
    frames = []
    for path in paths:
        with DemoFile(path) as f:
            for p, demo, cam, n in plan:
                if p == path and n:
                    frames.append(np.asarray(f.obs(demo, f"{cam}_image", slice(0, n, stride)), dtype=np.uint8))
    return np.concatenate(frames)[:max_frames], sources


# --------------------------------------------------------------------------- CLI -----------
def add_arguments(p: argparse.ArgumentParser) -> None:
    d = MAEConfig()
    p.add_argument("--dataset", nargs="+", required=True, help="HDF5 demonstration file(s)")
    p.add_argument("--out", required=True, help="output folder; becomes encoder id vit-mae:<out>")
    p.add_argument("--cameras", nargs="*", default=None, help="camera names (default: every <cam>_image key)")
    for name in ("steps", "batch_size", "patch_size", "dim", "depth", "heads", "num_tokens", "decoder_dim",
                 "decoder_depth", "max_frames", "seed", "warmup_steps"):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(d, name))
    for name in ("lr", "weight_decay", "mask_ratio"):
        p.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(d, name))
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")


def run(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    fields = {f.name for f in dataclasses.fields(MAEConfig)}
    try:
        cfg = MAEConfig(**{k: v for k, v in vars(args).items() if k in fields})
        frames, sources = load_frames(args.dataset, args.cameras, cfg.max_frames)
        cfg.vit_config(int(frames.shape[1]))  # patch size / token grid fit the images
    except (ValueError, FileNotFoundError) as e:  # DatasetError is a ValueError
        print(f"prism pretrain-encoder: {e}", file=sys.stderr)
        return 2
    print(f"[mae] {len(frames)} frames {frames.shape[1]}x{frames.shape[2]} from {len(sources)} file(s)")
    model, history = pretrain_mae(frames, cfg)
    held_out = frames[:: max(1, len(frames) // 256)][:256]
    out = save_encoder(model, args.out, {"datasets": sources, "history": history,
                                         "final_reconstruction_loss": reconstruction_loss(model, held_out)})
    print(f"[mae] wrote {out}; use it as --encoder vit-mae:{out}")
    return 0
