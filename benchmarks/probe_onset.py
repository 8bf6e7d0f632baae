"""When does a policy start to move after a wait? A teacher-forced probe of action onsets.

On the timing tasks the expert holds still (beside the knob, holding the vegetable) and starts
its next motion a fixed time after an event it saw. This probe replays demonstrations
teacher-forced (each whole demo as one window, as in training) and compares, for every
hold -> move transition of the demonstrated action chunks, the memory step at which the
demonstration starts to move with the first step at which the policy's predicted chunk does.

    hold    >= --min-hold consecutive memory steps whose chunk moves less than --hold
    onset   the first later step whose chunk moves more than --move (mean |action| over the
            chunk and over --dims, the arm's translation by default)
    error   predicted onset - demonstrated onset, in memory steps: 0 = moves when the
            demonstration does, +1 = one step after it (by then the policy's inputs already show
            the demonstrated motion), < 0 = too early; "never" = no predicted move before the
            demo ends

It runs twice: with the previous-action tokens the policy was trained with, and with them
hidden (every one the learned "no action" token, as ``prev_action_drop=1`` does). A policy that
times its move from memory anticipates the onset in both; one that reads "keep doing what I
did" from its previous action (the copycat shortcut) waits for the demonstration to move first,
and, with the token hidden, stops holding still.

    python benchmarks/probe_onset.py DATA.hdf5 --checkpoints RUN_A/policy RUN_B/policy \\
        --json benchmarks/results/probe_onset_cookmeat.json
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import h5py
import numpy as np
import torch

from prism.evaluation.report import write_json


def transitions(motion: np.ndarray, hold: float, move: float, min_hold: int) -> list[tuple[int, int]]:
    """(hold start, onset) of every hold -> move transition in a per-step motion trace."""
    out, i, n = [], 0, len(motion)
    while i < n:
        if motion[i] >= hold:
            i += 1
            continue
        j = i
        while j < n and motion[j] < hold:
            j += 1
        if j - i >= min_hold:
            k = j
            while k < n and motion[k] <= move:
                k += 1
            if k < n:
                out.append((i, k))
        i = j
    return out


def first_move(motion: np.ndarray, start: int, move: float) -> int | None:
    after = np.nonzero(motion[start:] > move)[0]
    return None if not len(after) else int(start + after[0])


def _motion(chunks: torch.Tensor, dims: list[int]) -> np.ndarray:
    """(T, H, Da) chunks -> (T,) mean |action| over the chunk and the chosen dims."""
    return chunks[..., dims].abs().mean((1, 2)).numpy()


def probe(dataset: Path, checkpoint: Path, window: int, dims: list[int], hold: float, move: float,
          min_hold: int) -> dict:
    from prism.evaluate import Checkpoint

    ck = Checkpoint.load(checkpoint)
    policy = ck.policy.eval()
    ds = ck.history_dataset(dataset, window, in_memory=True)
    with h5py.File(dataset, "r") as f:
        meta = {d: json.loads(f[f"data/{d}"].attrs["ep_meta"]) for d in f["data"]}
    last = {}  # per demo, the window that ends latest: with the demo shorter than a window, it holds all of it
    for i in range(len(ds)):
        d, t = ds.window(i)
        if d not in last or t > last[d][1]:
            last[d] = (i, t)
    trained_drop = policy.config.prev_action_drop
    rows = []
    for d, (i, _) in sorted(last.items()):
        item = ds[i]
        real = ~item["observation.state_is_pad"]
        if bool(real.all()):
            raise ValueError(f"{dataset}:{d} is longer than one window of {window} memory steps; "
                             "give a --window that holds the longest demo")
        batch = {k: (v[None] if isinstance(v, torch.Tensor) else v) for k, v in item.items()}
        truth = _motion(item["action"][real], dims)
        pred = {}
        try:  # the policy reads the switch at every call; hide the token, then restore what it was trained with
            for cond, drop in (("with_previous_action", trained_drop), ("previous_action_hidden", 1.0)):
                policy.config.prev_action_drop = drop
                pred[cond] = _motion(policy.predict_action_chunk(batch)[0][real], dims)
        finally:
            policy.config.prev_action_drop = trained_drop
        for n, (h0, onset) in enumerate(transitions(truth, hold, move, min_hold)):
            row = {"demo": d, "transition": n, "memory_class": meta[d].get("memory_class"),
                   "params": meta[d].get("params", {}), "hold_start": h0, "onset": onset}
            for cond, m in pred.items():
                p = first_move(m, h0, move)
                row[cond] = {"onset": p, "error": None if p is None else p - onset,
                             "moved_during_hold": bool((m[h0:onset] > move).any())}
            rows.append(row)
    return {"checkpoint": str(checkpoint), "policy": policy.name, "prev_action_drop": trained_drop,
            "memory_stride": ck.memory_stride, "demos": len(last), "transitions": len(rows),
            "summary": summarize(rows), "rows": rows}


def summarize(rows: list[dict]) -> dict:
    """Per condition and per (transition, memory class): counts of early / on the step / one late / later / never."""
    out: dict = {}
    for cond in ("with_previous_action", "previous_action_hidden"):
        groups = defaultdict(list)
        for r in rows:
            groups[f"transition {r['transition']}, class {r['memory_class']}"].append(r[cond]["error"])
        out[cond] = {}
        for g, errs in sorted(groups.items()):
            e = [x for x in errs if x is not None]
            out[cond][g] = {"n": len(errs), "early": sum(x < 0 for x in e), "on_the_step": sum(x == 0 for x in e),
                            "one_late": sum(x == 1 for x in e), "later": sum(x > 1 for x in e),
                            "never": len(errs) - len(e), "mean_error": float(np.mean(e)) if e else None}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, help="demos with their feature cache (e.g. CookMeat-lite)")
    p.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    p.add_argument("--window", type=int, default=64, help="memory steps per window: at least the longest demo's")
    p.add_argument("--dims", type=int, nargs="+", default=[0, 1, 2], help="action dims that measure motion")
    p.add_argument("--hold", type=float, default=0.05, help="a chunk below this mean |action| holds still")
    p.add_argument("--move", type=float, default=0.1, help="a chunk above this mean |action| moves")
    p.add_argument("--min-hold", type=int, default=3, help="memory steps a hold lasts at least")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=Path("benchmarks/results/probe_onset_cookmeat.json"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    results = []
    for ck in args.checkpoints:
        r = probe(args.dataset, ck, args.window, args.dims, args.hold, args.move, args.min_hold)
        results.append(r)
        print(f"{ck}  ({r['policy']}, trained with prev_action_drop={r['prev_action_drop']}, {r['transitions']} onsets)")
        for cond, groups in r["summary"].items():
            for g, s in groups.items():
                mean = "n/a" if s["mean_error"] is None else f"{s['mean_error']:+.2f}"
                print(f"  {cond:<23s} {g:<22s} n={s['n']:<3d} early {s['early']:<3d} on the step {s['on_the_step']:<3d} "
                      f"one late {s['one_late']:<3d} later {s['later']:<3d} never {s['never']:<3d} mean {mean}")
    write_json(args.json, {"probe": "action_onset", "dataset": str(args.dataset),
                           "thresholds": {"hold": args.hold, "move": args.move, "min_hold": args.min_hold,
                                          "dims": args.dims},
                           "results": results})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
