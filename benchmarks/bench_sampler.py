"""Sampler throughput from cached features vs the cost of a PRISM training step.

Target (issue 4): at n=512 memory steps, batch 32, the sampler delivers at least 10x the
samples per second that a training step consumes on the same machine, so training never
waits for data.

    python benchmarks/bench_sampler.py --out bench_sampler.json                 # synthetic data
    python benchmarks/bench_sampler.py --dataset demos.hdf5 --encoder patch16   # your data
    python benchmarks/bench_sampler.py --memory-steps 16 --batches 3 --train-steps 2   # smoke run

Without ``--dataset`` a synthetic robomimic-layout file is written to a temporary folder
(32x32 frames: the cached tokens, not the pixels, are what the sampler reads, and patch16 gives
K=16, D=48 at any image size). Run on a quiet machine; the JSON records the load average and
thread count it ran under.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from prism.evaluation.report import write_json


def write_synthetic(path: Path, demos: int, length: int, image_size: int, state_dim: int = 16,
                    action_dim: int = 11, seed: int = 0) -> Path:
    import h5py

    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Synthetic", "type": 1, "env_kwargs": {}})
        for d in range(demos):
            g = data.create_group(f"demo_{d}")
            g.attrs["num_samples"] = length
            g.attrs["ep_meta"] = json.dumps({"lang": f"synthetic task {d % 4}"})
            g.create_dataset("actions", data=rng.standard_normal((length, action_dim)).astype(np.float32))
            g.create_dataset("states", data=np.zeros((length, 2)))
            obs = g.create_group("obs")
            obs.create_dataset("robot0_proprio", data=rng.standard_normal((length, state_dim)).astype(np.float32))
            for cam in ("robot0_agentview_center", "robot0_eye_in_hand"):
                obs.create_dataset(f"{cam}_image",
                                   data=rng.integers(0, 255, (length, image_size, image_size, 3), dtype=np.uint8))
    return path


def time_sampler(ds, batch_size: int, num_workers: int, batches: int, warmup: int = 2) -> dict:
    loader = DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=num_workers,
                        persistent_workers=num_workers > 0, drop_last=True,
                        generator=torch.Generator().manual_seed(0))
    it = iter(loader)
    for _ in range(warmup):
        next(it)
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        n += len(batch["observation.state"])
    dt = time.perf_counter() - t0
    return {"num_workers": num_workers, "batches": batches, "seconds": dt, "samples_per_s": n / dt,
            "batch_ms": 1000 * dt / batches}


def time_train_step(ds, batch_size: int, steps: int, policy_name: str, model_kw: dict, warmup: int = 1) -> dict:
    from prism.policies.registry import make_policy

    torch.manual_seed(0)
    policy = make_policy(policy_name, **ds.policy_overrides(), **model_kw)
    policy.set_normalization(ds.stats)
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=5e-4, weight_decay=0.01)
    loader = DataLoader(ds, batch_size=batch_size, shuffle=True, drop_last=True,
                        generator=torch.Generator().manual_seed(1))
    batch = next(iter(loader))  # one fixed batch: this times the step, not the data
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        loss, _ = policy(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)
    return {"policy": policy_name, "model": model_kw, "parameters": policy.num_parameters(), "steps": steps,
            "step_s_median": step_s, "step_s_all": times, "samples_per_s": batch_size / step_s}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default=None, help="HDF5 file (default: a synthetic one)")
    p.add_argument("--encoder", default="patch16")
    p.add_argument("--memory-steps", type=int, default=512)
    p.add_argument("--memory-stride", type=int, default=1)
    p.add_argument("--chunk-size", type=int, default=32)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--num-workers", type=int, nargs="+", default=[0, 2])
    p.add_argument("--batches", type=int, default=30, help="timed sampler batches per worker setting")
    p.add_argument("--in-memory", action="store_true")
    p.add_argument("--train-steps", type=int, default=3, help="timed training steps after one warm-up (0: skip)")
    p.add_argument("--policy", default="prism")
    p.add_argument("--d-model", type=int, default=128)
    p.add_argument("--n-layers", type=int, default=4)
    p.add_argument("--n-heads", type=int, default=4)
    p.add_argument("--synthetic-demos", type=int, default=8)
    p.add_argument("--synthetic-length", type=int, default=1200)
    p.add_argument("--threads", type=int, default=1, help="torch threads for the training step")
    p.add_argument("--out", default=None, help="JSON file to write (also printed)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from prism.data.sampler import HistoryDataset

    tmp = None
    path = args.dataset
    if path is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_sampler_")
        path = write_synthetic(Path(tmp.name) / "synthetic.hdf5", args.synthetic_demos, args.synthetic_length, 32)
    t0 = time.perf_counter()
    ds = HistoryDataset(path, encoder_id=args.encoder, memory_steps=args.memory_steps,
                        memory_stride=args.memory_stride, chunk_size=args.chunk_size, in_memory=args.in_memory)
    setup_s = time.perf_counter() - t0
    result = {
        "benchmark": "sampler_vs_train_step", "dataset": str(args.dataset or "synthetic"), "encoder": args.encoder,
        "memory_steps": args.memory_steps, "memory_stride": args.memory_stride, "batch_size": args.batch_size,
        "chunk_size": args.chunk_size, "in_memory": args.in_memory, "windows": len(ds),
        "layout": {k: (list(v) if isinstance(v, tuple) else v) for k, v in ds.policy_overrides().items()},
        "setup_s_including_cache_build": setup_s,
        "machine": {"cpus": os.cpu_count(), "loadavg_before": os.getloadavg(), "torch": torch.__version__,
                    "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
                    "platform": platform.platform()},
        "sampler": [time_sampler(ds, args.batch_size, w, args.batches) for w in args.num_workers],
    }
    if args.train_steps:
        model_kw = {"d_model": args.d_model, "n_layers": args.n_layers, "n_heads": args.n_heads}
        result["train_step"] = time_train_step(ds, args.batch_size, args.train_steps, args.policy, model_kw)
        best = max(s["samples_per_s"] for s in result["sampler"])
        result["ratio_sampler_to_train"] = best / result["train_step"]["samples_per_s"]
        result["target_ratio"] = 10.0
        result["meets_target"] = result["ratio_sampler_to_train"] >= 10.0
    result["machine"]["loadavg_after"] = os.getloadavg()
    print(json.dumps(result, indent=2))
    if args.out:
        write_json(args.out, result)
    if tmp is not None:
        ds.close()
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
