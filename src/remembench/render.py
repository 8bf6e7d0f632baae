"""``remembench render TASK --seed S --out FILE``: a PNG of both cameras, or an MP4 of the expert's episode."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from remembench.kitchen.cameras import IMAGE_KEYS


def side_by_side(images: dict) -> np.ndarray:
    return np.concatenate([images[k] for k in IMAGE_KEYS], axis=1)


def render_to_file(task: str, out: Path, variant: str = "lite", seed: int = 0, size: int = 256,
                   memoryless: bool = False) -> Path:
    import imageio.v2 as imageio

    from remembench.registry import make
    from remembench.rollout import run_expert_episode

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".png", ".mp4", ".gif"):
        raise ValueError(f"--out must end in .png (both cameras at reset) or .mp4/.gif (expert episode), got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    env = make(task, variant, render=False, camera_size=size)
    try:
        if suffix == ".png":
            env.reset(seed=seed)
            imageio.imwrite(out, side_by_side(env.unwrapped.render_cameras()))
        else:
            res = run_expert_episode(env, seed=seed, memoryless=memoryless, record=True)
            frames = [side_by_side(f) for f in res.frames]
            if suffix == ".mp4":
                imageio.mimwrite(out, frames, fps=20, macro_block_size=8)
            else:
                imageio.mimwrite(out, frames[::2], duration=0.1)
            print(f"{task}-{variant} seed {seed}: success={res.success} in {res.steps} steps")
    finally:
        env.close()
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task")
    parser.add_argument("--variant", default="lite", choices=["lite", "full"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help=".png: both cameras at reset; .mp4: expert episode")
    parser.add_argument("--size", type=int, default=256, help="camera resolution (square)")
    parser.add_argument("--memoryless", action="store_true", help="film the memoryless expert instead")


def run(args) -> int:
    path = render_to_file(args.task, args.out, args.variant, args.seed, args.size, args.memoryless)
    print(f"wrote {path}")
    return 0
