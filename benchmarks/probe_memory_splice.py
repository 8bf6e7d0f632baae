"""Does a trained policy use its memory? A counterfactual probe on WashAndReturnToContainer demos.

Closed-loop success mixes memory with manipulation. This probe isolates the memory: for pairs of
held-out demonstrations from opposite saucers, it splices the pick phase of one demo (up to a step
at the sink, between the two lateral moves) in front of the wash-and-return phase of the other,
and reads the policy's lateral action at the still point two memory steps before the return
move starts. A policy that uses its memory follows the spliced history (turns to the other
saucer); one that reads the side off the current observation does not.

    python benchmarks/probe_memory_splice.py DATASET.hdf5 --first-demo 60 \
        --checkpoints outputs/quickstart/runs/prism/policy outputs/quickstart/runs/prism-nomem/policy \
        --json benchmarks/results/probe_memory_splice.json

``--first-demo`` skips the demos the checkpoints were trained on (collection is seeded, so a
larger collection with the same seed starts with the training demos).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import h5py
import numpy as np
import torch

from prism.evaluation.report import write_json

LATERAL = 1  # action dim of the arm's y translation: the saucers sit at +-y


def _phases(item: dict) -> tuple[int, int, int]:
    """(first real step, a step at the sink between the lateral moves, onset of the return move)."""
    true = item["action"][:, 0]
    real = torch.nonzero(~item["observation.state_is_pad"]).flatten().tolist()
    big = [j for j in real if abs(float(true[j, LATERAL])) > 0.5]
    onset = big[-1]
    while onset - 1 in big:
        onset -= 1
    before = [j for j in big if j < onset - 1]
    if not before:
        raise ValueError("demo has no lateral move before the return")
    return real[0], (before[-1] + onset) // 2, onset


def _cut(item: dict, lo: int, hi: int | None) -> dict:
    per_step = ("observation.state", "observation.state_is_pad", "observation.timestep", "action", "action_is_pad")
    out = {k: (v[lo:hi] if (k in per_step or k.startswith("observation.features.")) else v) for k, v in item.items()}
    out["observation.timestep"] = torch.arange(len(out["observation.state"]))
    return out


def _join(a: dict, b: dict) -> dict:
    out = dict(b)
    for k, v in b.items():
        if isinstance(v, torch.Tensor) and k in a and k != "task" and not k.startswith("observation.previous_action"):
            out[k] = torch.cat([a[k], v])
    out["observation.timestep"] = torch.arange(len(out["observation.state"]))
    return out


def _lateral(policy, item: dict, step: int) -> float:
    batch = {k: (v[None] if isinstance(v, torch.Tensor) else v) for k, v in item.items()}
    with torch.no_grad():
        return float(policy.predict_action_chunk(batch)[0, step, :, LATERAL].mean())


def probe(dataset: Path, checkpoint: Path, first_demo: int, window: int = 64) -> dict:
    from prism.data.sampler import HistoryDataset
    from prism.evaluate import Checkpoint

    ck = Checkpoint.load(checkpoint)
    policy = ck.policy.eval()
    ds = HistoryDataset(dataset, encoder_id=ck.adapter.encoder_id, memory_steps=window, memory_stride=ck.memory_stride,
                        chunk_size=policy.config.chunk_size, text_dim=policy.config.text_dim, windows="cover",
                        in_memory=True)
    with h5py.File(dataset, "r") as f:
        side = {d: json.loads(f[f"data/{d}"].attrs["ep_meta"])["memory_class"] for d in f["data"]}
    items = {}
    for i in range(len(ds)):
        d, t = ds.window(i)
        if int(d.split("_")[1]) >= first_demo and d not in items:  # the first window of a demo is phase 0
            items[d] = ds[i]
    groups = {c: [d for d in sorted(items) if side[d] == c] for c in (0, 1)}
    own = spliced = pairs = 0
    for a, b in zip(groups[0], groups[1]):
        for x, y in ((a, b), (b, a)):
            X, Y = items[x], items[y]
            sx, kx, onx = _phases(X)
            sy, ky, _ = _phases(Y)
            truth = np.sign(float(X["action"][onx, 0, LATERAL]))
            still = onx - 2
            v_own = _lateral(policy, _cut(X, sx, None), still - sx)
            mixed = _join(_cut(Y, sy, ky), _cut(X, kx, None))
            v_mix = _lateral(policy, mixed, (ky - sy) + (still - kx))
            own += int(np.sign(v_own) == truth)
            spliced += int(np.sign(v_mix) == -truth)
            pairs += 1
    return {"checkpoint": str(checkpoint), "policy": policy.name, "memory_steps": policy.config.memory_steps,
            "pairs": pairs, "own_history_true_side": own, "spliced_history_follows_history": spliced,
            "own_rate": own / pairs, "follows_spliced_rate": spliced / pairs}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, help="WashAndReturnToContainer demos with their feature cache")
    p.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    p.add_argument("--first-demo", type=int, default=0, help="skip demos with a lower index (the training demos)")
    p.add_argument("--window", type=int, default=64, help="memory steps per window (the training windows' T)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=Path("benchmarks/results/probe_memory_splice.json"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for ck in args.checkpoints:
        r = probe(args.dataset, ck, args.first_demo, args.window)
        rows.append(r)
        print(f"{r['policy']:<12s} n={r['memory_steps']:<3d} own history -> true side {r['own_history_true_side']}/"
              f"{r['pairs']}; spliced opposite history -> follows it {r['spliced_history_follows_history']}/{r['pairs']}")
    write_json(args.json, {"probe": "memory_splice", "dataset": str(args.dataset), "first_demo": args.first_demo,
                           "results": rows})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
