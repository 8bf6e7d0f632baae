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

import torch


def held_out_file(held_out_dir: Path, training_file: str) -> Path:
    """The held-out file of a run's task: the same file name in ``held_out_dir``."""
    path = held_out_dir / Path(training_file).name
    if not path.is_file():
        raise FileNotFoundError(f"no held-out demonstrations {path} for training file {training_file}")
    return path


def score_run(run_dir: Path, held_out_dir: Path, batch_size: int) -> dict:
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
    return {"run": str(run_dir), "seed": cfg.seed, "steps": points[-1]["step"], "held_out_file": str(held),
            "held_out_demos": len(dataset.demo_keys), "held_out_windows": len(dataset), "checkpoints": points}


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


def picks(rows: list[dict]) -> dict:
    """Per task: the runs ranked by final held-out loss, and what each criterion would pick."""
    out = {}
    for task in sorted({r["task"] for r in rows}):
        mine = [r for r in rows if r["task"] == task]
        by_val = min(mine, key=lambda r: r["checkpoints"][-1]["held_out_loss"])
        by_train = min(mine, key=lambda r: r["checkpoints"][-1]["training_loss_logged"])
        out[task] = {
            "runs": [{"steps": r["steps"], "seed": r["seed"], "held_out_loss": r["checkpoints"][-1]["held_out_loss"],
                      "success": r["success"]}
                     for r in sorted(mine, key=lambda r: r["checkpoints"][-1]["held_out_loss"])],
            "lowest_held_out_loss_picks": {"steps": by_val["steps"], "seed": by_val["seed"],
                                           "success": by_val["success"]},
            "lowest_training_loss_picks": {"steps": by_train["steps"], "seed": by_train["seed"],
                                           "success": by_train["success"]},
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
    parser.add_argument("--note", action="append", default=[], help="a line for the JSON's notes (repeatable)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = time.time()
    rows = []
    for cell in grid_cells(args.grids):
        row = score_run(cell.pop("run_dir"), args.held_out_dir, args.batch_size)
        rows.append({**cell, **row})
    out = {"what": "held-out behaviour-cloning loss of trained policies against their closed-loop success",
           "date": time.strftime("%Y-%m-%d"), "machine": f"{platform.processor() or platform.machine()}, "
           f"{args.threads} torch thread(s)", "seconds": round(time.time() - start, 1), "runs": rows,
           "per_task": picks(rows), "notes": args.note}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1))
    print(json.dumps(out["per_task"], indent=1))
    if args.plot is not None:
        plot(rows, args.plot)
    print(f"wrote {args.json}" + (f" and {args.plot}" if args.plot else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
