"""Training throughput on cached features: supervised timesteps per second, PRISM vs ``full``.

One optimizer step of the real trainer (``prism.train.Trainer.train_step``: augmentation,
forward, backward, clipping, AdamW) on pre-collated batches of random cached features, so data
loading is excluded. A supervised timestep is one step of a window whose action chunk is in the
loss (every step of the window: the policy trains on all of them at once).

    python benchmarks/bench_train_throughput.py --out results/train_throughput.json
    python benchmarks/bench_train_throughput.py --quick          # seconds: checks the script works

Timings need a quiet machine: set --threads and do not run other jobs meanwhile; the JSON
records the load average before and after the run.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import Dataset, default_collate

from prism.evaluation.report import write_json


class RandomFeatureWindows(Dataset):
    """Windows of random cached features with the item keys of prism.data.sampler.HistoryDataset."""

    def __init__(self, num: int, steps: int, chunk: int, state_dim: int, action_dim: int, cameras: tuple[str, ...],
                 tokens: int, feature_dim: int, text_dim: int, seed: int = 0):
        self.num, self.steps, self.chunk = num, steps, chunk
        self.state_dim, self.action_dim, self.cameras = state_dim, action_dim, cameras
        self.tokens, self.feature_dim, self.text_dim, self.seed = tokens, feature_dim, text_dim, seed
        self.stats = {}

    def __len__(self) -> int:
        return self.num

    def policy_overrides(self) -> dict:
        return dict(state_dim=self.state_dim, action_dim=self.action_dim, cameras=self.cameras,
                    tokens_per_camera=self.tokens, feature_dim=self.feature_dim, memory_steps=self.steps,
                    chunk_size=self.chunk)

    def __getitem__(self, i: int) -> dict:
        g = torch.Generator().manual_seed(self.seed + i)
        item = {"observation.state": torch.randn(self.steps, self.state_dim, generator=g),
                "action": torch.randn(self.steps, self.chunk, self.action_dim, generator=g),
                "task": torch.randn(self.text_dim, generator=g),
                "observation.state_is_pad": torch.zeros(self.steps, dtype=torch.bool)}
        for cam in self.cameras:
            item[f"observation.features.{cam}"] = torch.randn(self.steps, self.tokens, self.feature_dim,
                                                              generator=g).half()
        return item


def measure(policy: str, memory: int, args: argparse.Namespace) -> dict:
    from prism.run_config import RunConfig
    from prism.train import Trainer, _batch_to

    cams = tuple(f"camera{i}" for i in range(args.cameras))
    data = RandomFeatureWindows(args.batch_size * 2, memory, args.chunk, args.state_dim, args.action_dim, cams,
                                args.tokens_per_camera, args.feature_dim, args.text_dim)
    model = {"policy": policy, "d_model": args.d_model, "n_layers": args.layers, "n_heads": args.heads,
             "head_hidden": args.d_model * 2, "memory_steps": memory, "text_dim": args.text_dim}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = RunConfig.from_dict({
            "name": "bench", "output_dir": tmp, "model": model,
            "data": {"path": "random", "chunk_size": args.chunk},
            "train": {"max_steps": args.steps + args.warmup, "batch_size": args.batch_size, "warmup_steps": 0,
                      "device": args.device, "precision": args.precision, "progress": False,
                      "tensorboard": False, "augment": {"proprio_noise_std": 0.005}}})
        trainer = Trainer(cfg, dataset=data)
    batches = [_batch_to(default_collate([data[j] for j in trainer.sampler.global_batch(0, i)]), trainer.device)
               for i in range(2)]
    sync = torch.cuda.synchronize if trainer.device.type == "cuda" else (lambda: None)
    if trainer.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for i in range(args.warmup):
        trainer.train_step([batches[i % 2]], i)
    sync()
    t0, timesteps = time.perf_counter(), 0
    for i in range(args.steps):
        _, n = trainer.train_step([batches[i % 2]], args.warmup + i)
        timesteps += n
    sync()
    seconds = time.perf_counter() - t0
    out = {"policy": policy, "memory_steps": memory, "batch_size": args.batch_size, "steps": args.steps,
           "seconds": seconds, "timesteps_per_s": timesteps / seconds, "steps_per_s": args.steps / seconds,
           "parameters": trainer.policy.num_parameters(),
           "tokens_per_step": trainer.policy.config.tokens_per_step}
    if trainer.device.type == "cuda":
        out["peak_memory_bytes"] = torch.cuda.max_memory_allocated()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policies", nargs="+", default=["prism", "full"])
    p.add_argument("--memory", nargs="+", type=int, default=[64, 512], help="memory budgets n (window = n)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--steps", type=int, default=10, help="timed optimizer steps")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    p.add_argument("--d-model", type=int, default=256)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--cameras", type=int, default=2)
    p.add_argument("--tokens-per-camera", type=int, default=16)
    p.add_argument("--feature-dim", type=int, default=128)
    p.add_argument("--state-dim", type=int, default=16)
    p.add_argument("--action-dim", type=int, default=11)
    p.add_argument("--chunk", type=int, default=32)
    p.add_argument("--text-dim", type=int, default=384)
    p.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="tiny sizes and 2 steps: checks the script runs")
    p.add_argument("--out", type=Path, default=Path("results/train_throughput.json"))
    args = p.parse_args(argv)
    if args.quick:
        args.memory = [4, 8]
        args.batch_size, args.steps, args.warmup = 2, 2, 1
        args.d_model, args.layers, args.heads, args.tokens_per_camera, args.feature_dim = 32, 3, 2, 4, 16
        args.chunk, args.text_dim = 4, 16
    torch.set_num_threads(args.threads)
    os.environ.setdefault("PRISM_TEXT_ENCODER", "hash")
    load_before = os.getloadavg()
    results = []
    for policy in args.policies:
        for n in args.memory:
            try:
                r = measure(policy, n, args)
            except (RuntimeError, MemoryError) as e:  # e.g. out of memory at n=512 for `full`
                r = {"policy": policy, "memory_steps": n, "error": str(e).splitlines()[0][:300]}
                if torch.cuda.is_available():
                    torch.cuda.empty_cache()
            results.append(r)
            shown = f"{r['timesteps_per_s']:.1f} supervised timesteps/s" if "error" not in r else r["error"]
            print(f"{policy:>8s} n={n:<4d} {shown}", flush=True)
    report = {"benchmark": "train_throughput", "quick": args.quick, "settings": vars(args) | {"out": str(args.out)},
              "torch": torch.__version__, "python": sys.version.split()[0], "machine": platform.machine(),
              "device_name": torch.cuda.get_device_name() if args.device != "cpu" and torch.cuda.is_available()
              else platform.processor() or "cpu",
              "threads": torch.get_num_threads(), "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
              "results": results}
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
