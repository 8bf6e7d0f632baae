"""Does a held-out loss tell which trained policy succeeds more often in closed loop?

Takes the ``results.json`` of one or more ``prism experiment grid`` runs. For every cell, its run
folder's kept checkpoints (``checkpoints/step_*/policy``) are scored on demonstrations that no run
trained on: a separately collected file per task (another collection seed) with the training
file's name, in ``--held-out-dir``. Each run is windowed as it was trained (its ``config.yaml``,
only ``data.path`` replaced) and scored with ``prism.training.validation.validation_loss``.

Per task, the runs (which may differ in training length, seed, or anything else) are ranked by
the held-out loss of their final policy; the JSON records each run's losses, the training loss
logged at the same step, its closed-loop success and trial count, and per task which run the
held-out loss and the training loss would pick. The plot shows success against held-out loss.

``--decision`` adds a loss on the memory-dependent choice alone: each held-out demonstration is
replayed (no rendering; ``probe_cue_legibility.replay_labels``) to flag its decision steps (the
memory is needed and the expert has not yet committed), and the L1 error of the predicted chunk,
in normalised action units, is averaged over the memory steps that fall on them. An average
over every step weighs the few decision steps of a 300-step demo next to nothing.

    python benchmarks/validation_loss_study.py --grids outputs/steps1000/results.json \\
        outputs/steps2000/results.json --held-out-dir outputs/heldout \\
        --json benchmarks/results/validation_loss_study.json --plot benchmarks/results/validation_loss_study.png
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from prism.evaluation.report import write_json


def held_out_file(held_out_dir: Path, training_file: str) -> Path:
    """The held-out file of a run's task: the same file name in ``held_out_dir``."""
    path = held_out_dir / Path(training_file).name
    if not path.is_file():
        raise FileNotFoundError(f"no held-out demonstrations {path} for training file {training_file}")
    return path


def score_run(run_dir: Path, held_out_dir: Path, batch_size: int, decisions: dict | None = None) -> dict:
    """Held-out loss of every kept checkpoint of one run, with the training loss logged at that step."""
    from prism import load_policy
    from prism.run_config import RunConfig
    from prism.train import build_dataset, resolve_window
    from prism.training.validation import validation_loss

    cfg = RunConfig.load(run_dir / "config.yaml")
    held = held_out_file(held_out_dir, cfg.data.path)
    cfg = RunConfig.from_dict({**cfg.to_dict(), "data": {**cfg.to_dict()["data"], "path": str(held)}})
    _, window, chunk, text_dim = resolve_window(cfg)
    dataset = build_dataset(cfg, window, chunk, text_dim)
    logged = {}
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if "loss" in row:
            logged[row["step"]] = row["loss"]
    points = []
    for ck in sorted((run_dir / "checkpoints").glob("step_*"), key=lambda p: int(p.name[5:])):
        step = int(ck.name[5:])
        metrics = validation_loss(load_policy(ck / "policy"), dataset, batch_size=batch_size)
        points.append({"step": step, "held_out_loss": round(metrics["loss"], 5),
                       "held_out_action_l1": round(metrics.get("action_l1", float("nan")), 5),
                       "training_loss_logged": logged.get(step)})
        print(f"  {run_dir}: step {step}, held-out loss {metrics['loss']:.4f}", flush=True)
    row = {"run": str(run_dir), "seed": cfg.seed, "steps": points[-1]["step"], "held_out_file": str(held),
           "held_out_demos": len(dataset.demo_keys), "held_out_windows": len(dataset), "checkpoints": points}
    if decisions is not None:  # {held-out file: labels}, filled on first use
        if str(held) not in decisions:
            decisions[str(held)] = decision_labels(held)
        err = decision_error(load_policy(run_dir / "policy"), dataset, decisions[str(held)])
        row["final_policy"] = {k: (round(v, 5) if isinstance(v, float) else v) for k, v in err.items()}
        print(f"  {run_dir}: decision L1 {err['decision_l1']:.4f}, elsewhere {err['other_l1']:.4f}", flush=True)
    return row


def decision_labels(held_out: Path) -> dict[str, np.ndarray]:
    """Per held-out demo, the control steps at the memory-dependent decision (replayed)."""
    import h5py

    import remembench
    from probe_cue_legibility import replay_labels

    with h5py.File(held_out, "r") as f:
        demos = sorted(f["data"].keys(), key=lambda k: int(k.split("_")[1]))
        meta = json.loads(f["data"][demos[0]].attrs["ep_meta"])
        env = remembench.make(meta["task"], meta["variant"], render=False,
                              horizon=max(f["data"][d]["actions"].shape[0] for d in demos) + 1)
        try:
            return {d: replay_labels(env, f["data"][d])["decision_step"] for d in demos}
        finally:
            env.close()


@torch.no_grad()
def decision_error(policy, dataset, labels: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean L1 error (normalised actions, valid chunk entries) of the chunks predicted at decision
    steps and at every other step of the held-out windows."""
    policy.eval()
    sums = {"decision": [0.0, 0], "other": [0.0, 0]}
    for i in range(len(dataset)):
        demo, t = dataset.window(i)
        item = dataset[i]
        batch = {k: (v[None] if isinstance(v, torch.Tensor) else v) for k, v in item.items()}
        pred = policy.normalizer.action(policy.predict_action_chunk(batch))[0]      # (T, H, Da)
        target = policy.normalizer.action(batch["action"])[0]
        valid = ~item["action_is_pad"]                                             # (T, H)
        err = ((pred - target).abs().mean(-1) * valid).sum(-1)                     # (T,)
        for j, tj in enumerate(dataset.memory_steps_of(t)):
            if tj < 0 or not bool(valid[j].any()):
                continue
            key = "decision" if labels[demo][tj] else "other"
            sums[key][0] += float(err[j])
            sums[key][1] += int(valid[j].sum())
    out = {f"{k}_l1": (v[0] / v[1] if v[1] else float("nan")) for k, v in sums.items()}
    out["decision_entries"] = sums["decision"][1]
    return out


def grid_cells(grids: list[Path]) -> list[dict]:
    cells = []
    for path in grids:
        data = json.loads(path.read_text())
        for c in data["cells"]:
            cells.append({"task": c["task"], "policy": c["policy"], "success": c["success"],
                          "successes": c["successes"], "trials": c["trials"],
                          "run_dir": Path(c["checkpoint"]).parent, "grid": str(path),
                          "eval_seeds": data.get("eval_seeds")})
    return cells


def _pick(run: dict) -> dict:
    return {"steps": run["steps"], "seed": run["seed"], "success": run["success"]}


def picks(rows: list[dict]) -> dict:
    """Per task: the runs ranked by final held-out loss, and what each criterion would pick."""
    out = {}
    for task in sorted({r["task"] for r in rows}):
        mine = [r for r in rows if r["task"] == task]
        by_val = min(mine, key=lambda r: r["checkpoints"][-1]["held_out_loss"])
        by_train = min(mine, key=lambda r: r["checkpoints"][-1]["training_loss_logged"])
        out[task] = {
            "runs": [{"steps": r["steps"], "seed": r["seed"], "held_out_loss": r["checkpoints"][-1]["held_out_loss"],
                      **({"decision_l1": r["final_policy"]["decision_l1"]} if "final_policy" in r else {}),
                      "success": r["success"]}
                     for r in sorted(mine, key=lambda r: r["checkpoints"][-1]["held_out_loss"])],
            "lowest_held_out_loss_picks": _pick(by_val),
            "lowest_training_loss_picks": _pick(by_train),
            **({"lowest_decision_l1_picks": _pick(min(mine, key=lambda r: r["final_policy"]["decision_l1"]))}
               if all("final_policy" in r for r in mine) else {}),
            "best_success": max(r["success"] for r in mine),
            "mean_success": round(sum(r["success"] for r in mine) / len(mine), 3)}
    return out


def plot(rows: list[dict], path: Path) -> None:
    """One panel per task: closed-loop success against the final policy's held-out loss."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for r in (r for r in rows if r["task"] == task):
            x, y = r["checkpoints"][-1]["held_out_loss"], r["success"]
            ax.scatter(x, y, color="C0" if r["seed"] == 0 else "C1")
            ax.annotate(f"{r['steps']} st, seed {r['seed']}", (x, y), textcoords="offset points",
                        xytext=(4, 4), fontsize=7)
        ax.set(title=task, xlabel="held-out loss (final policy)", ylabel="closed-loop success")
        ax.set_ylim(-0.05, 1.0)
        ax.margins(x=0.3)  # room for the labels
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grids", nargs="+", type=Path, required=True,
                        help="results.json files of prism experiment grid (their run folders must be here)")
    parser.add_argument("--held-out-dir", type=Path, required=True,
                        help="folder with a held-out file per task, named like the runs' training files")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--plot", type=Path)
    parser.add_argument("--decision", action="store_true",
                        help="also score each final policy on the held-out decision steps (replays the demos)")
    parser.add_argument("--note", action="append", default=[], help="a line for the JSON's notes (repeatable)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = time.time()
    rows = []
    decisions = {} if args.decision else None
    for cell in grid_cells(args.grids):
        row = score_run(cell.pop("run_dir"), args.held_out_dir, args.batch_size, decisions)
        rows.append({**cell, **row})
    out = {"what": "held-out behaviour-cloning loss of trained policies against their closed-loop success",
           "date": time.strftime("%Y-%m-%d"), "machine": f"{platform.processor() or platform.machine()}, "
           f"{args.threads} torch thread(s)", "seconds": round(time.time() - start, 1), "runs": rows,
           "per_task": picks(rows), "notes": args.note}
    write_json(args.json, out)
    print(json.dumps(out["per_task"], indent=1))
    if args.plot is not None:
        plot(rows, args.plot)
    print(f"wrote {args.json}" + (f" and {args.plot}" if args.plot else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
