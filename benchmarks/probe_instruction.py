"""Does a trained policy read the number in its instruction? A counterfactual probe on CookMeat demos.

CookMeat states the cooking time only in words ("cook it for 5.5 seconds"). This probe replays
demonstrations teacher-forced (the whole demo as one window, as in training) twice: with the
demo's own instruction and with the same sentence stating another duration. A policy that reads
the duration changes its actions where the two durations call for different ones (the waiting
arm turns the knob off at a different time); one that ignores it predicts the same actions.

For each demo and each wrong duration it reports, over the demo's steps, the L1 error of the
predicted first actions against the demonstrated ones with the true and with the wrong
instruction, and how far the two predictions are apart (mean and largest per-step shift). It also
reports how far apart the file's distinct instructions sit as the policy reads them (after its
``normalize_language`` standardisation, when it has one): the mean distance between two of them
against the mean length of one. Statistics pooled over other tasks' instructions can crowd one
task's sentences together (``data.extra_paths``).

    python benchmarks/probe_instruction.py DATA.hdf5 --checkpoints RUN_A/policy RUN_B/policy \
        --json benchmarks/results/probe_instruction_cookmeat.json
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import h5py
import numpy as np
import torch

from prism.evaluation.report import write_json

DURATION = re.compile(r"for (\d+(?:\.\d+)?) seconds")


def _predict(policy, item: dict, task: torch.Tensor) -> torch.Tensor:
    batch = {k: (v[None] if isinstance(v, torch.Tensor) else v) for k, v in item.items()}
    batch["task"] = task[None]
    return policy.predict_action_chunk(batch)[0, :, 0]  # (T, Da): the action each step executes first


def instruction_spread(embeddings: np.ndarray, mean: np.ndarray | None = None, std: np.ndarray | None = None) -> dict:
    """Mean pairwise distance between instruction embeddings (n, D), standardised by ``mean``/``std``
    when given, and their mean norm: how far apart the policy sees them."""
    z = np.asarray(embeddings, np.float64)
    if mean is not None:
        z = (z - mean) / std
    n = len(z)
    if n < 2:
        raise ValueError(f"instruction spread needs two distinct instructions or more, got {n}")
    dist = np.linalg.norm(z[:, None] - z[None], axis=-1)[np.triu_indices(n, 1)]
    return {"instructions": n, "mean_distance": float(dist.mean()), "mean_norm": float(np.linalg.norm(z, axis=1).mean())}


def probe(dataset: Path, checkpoint: Path, durations: list[float], window: int) -> dict:
    from prism.encoders.text import encode_instructions, encoder_of_id
    from prism.evaluate import Checkpoint

    ck = Checkpoint.load(checkpoint)
    policy = ck.policy.eval()
    encoder = encoder_of_id(ck.adapter.text_encoder)
    ds = ck.history_dataset(dataset, window, in_memory=True)
    with h5py.File(dataset, "r") as f:
        meta = {d: json.loads(f[f"data/{d}"].attrs["ep_meta"]) for d in f["data"]}
    first = {}
    for i in range(len(ds)):
        d, _ = ds.window(i)
        first.setdefault(d, i)  # the first window of a demo is stride phase 0
    rows = []
    for d, i in sorted(first.items()):
        item = ds[i]
        instr = meta[d]["instruction"]
        m = DURATION.search(instr)
        if m is None:
            raise ValueError(f"{dataset}:{d}: instruction states no 'for N seconds': {instr!r}")
        true_d = float(m.group(1))
        real = ~item["observation.state_is_pad"]
        truth = item["action"][:, 0]
        own = _predict(policy, item, encode_instructions([instr], dim=policy.config.text_dim, encoder=encoder)[0])
        for other in durations:
            if other == true_d:
                continue
            swapped = DURATION.sub(f"for {other:g} seconds", instr)
            cf = _predict(policy, item, encode_instructions([swapped], dim=policy.config.text_dim, encoder=encoder)[0])
            rows.append({"demo": d, "duration_s": true_d, "stated_s": other,
                         "l1_true_instruction": float((own - truth)[real].abs().mean()),
                         "l1_wrong_instruction": float((cf - truth)[real].abs().mean()),
                         "prediction_shift": float((cf - own)[real].abs().mean()),
                         "max_step_shift": float((cf - own)[real].abs().mean(-1).max())})
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("l1_true_instruction", "l1_wrong_instruction",
                                                               "prediction_shift", "max_step_shift")}
    distinct = sorted({m["instruction"] for m in meta.values()})
    norm = policy.normalizer
    standardised = bool(policy.config.normalize_language)
    spread = instruction_spread(encode_instructions(distinct, dim=policy.config.text_dim, encoder=encoder).numpy(),
                                *((norm.task_mean.numpy(), norm.task_std.numpy()) if standardised else ()))
    return {"checkpoint": str(checkpoint), "policy": policy.name, "text_encoder": ck.adapter.text_encoder,
            "demos": len(first), "pairs": len(rows), **mean, "instruction_spread": spread,
            "language_standardised": standardised, "rows": rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, help="CookMeat demos with their feature cache")
    p.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    p.add_argument("--durations", type=float, nargs="+", default=[4.0, 5.5, 7.0], help="the lite task's durations")
    p.add_argument("--window", type=int, default=64, help="memory steps per window (the training windows' T)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=Path("benchmarks/results/probe_instruction_cookmeat.json"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    results = []
    for ck in args.checkpoints:
        r = probe(args.dataset, ck, args.durations, args.window)
        results.append(r)
        print(f"{r['policy']:<12s} {r['text_encoder']:<13s} L1 true instruction {r['l1_true_instruction']:.4f}, "
              f"wrong duration {r['l1_wrong_instruction']:.4f}, prediction shift {r['prediction_shift']:.4f} "
              f"(largest per step {r['max_step_shift']:.4f}) "
              f"({r['pairs']} pairs); instructions {r['instruction_spread']['mean_distance']:.2f} apart, "
              f"{r['instruction_spread']['mean_norm']:.2f} long")
    write_json(args.json, {"probe": "instruction_duration", "dataset": str(args.dataset), "results": results})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
