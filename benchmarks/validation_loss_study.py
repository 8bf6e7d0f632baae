"""Does a held-out loss tell which trained policy succeeds more often in closed loop?

For every run folder given, each kept checkpoint (``checkpoints/step_*/policy``) is scored on
demonstrations that no run trained on (a separately collected file per task, another collection
seed), with the run's own windowing (its ``config.yaml``, only ``data.path`` replaced) and
``prism.training.validation.validation_loss``. The runs' closed-loop success rates come from a
results JSON (``per_task[task][steps].success``, as ``training_length_validation.json``). It
writes the losses, the training loss logged at the same step, the success, and the rank
agreement (Spearman) between held-out loss and success over the final policies; and a plot.

    python benchmarks/validation_loss_study.py --runs RUN_DIR... --held-out-dir DIR \\
        --success benchmarks/results/training_length_validation.json \\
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


def held_out_file(held_out_dir: Path, training_file: str) -> Path:
    """The held-out file of a run's task: the same file name in ``held_out_dir``."""
    path = held_out_dir / Path(training_file).name
    if not path.is_file():
        raise FileNotFoundError(f"no held-out demonstrations {path} for training file {training_file}")
    return path


def score_run(run_dir: Path, held_out_dir: Path, batch_size: int) -> dict:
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
        print(f"  {run_dir.name} step {step}: held-out loss {metrics['loss']:.4f}", flush=True)
    task = json.loads((run_dir / "policy" / "training_data.json").read_text()).get("tasks", ["?"])[0]
    return {"run": run_dir.name, "task": task, "steps": points[-1]["step"], "held_out_file": str(held),
            "held_out_demos": len(dataset.demo_keys), "held_out_windows": len(dataset), "checkpoints": points}


def spearman(a: list[float], b: list[float]) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def plot(rows: list[dict], path: Path) -> None:
    """Per task, against the training length: held-out loss, training loss and success."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), sharex=True)
    for task in sorted({r["task"] for r in rows}):
        mine = sorted((r for r in rows if r["task"] == task), key=lambda r: r["steps"])
        steps = [r["steps"] for r in mine]
        axes[0].plot(steps, [r["checkpoints"][-1]["held_out_loss"] for r in mine], "o-", label=task)
        axes[1].plot(steps, [r["checkpoints"][-1]["training_loss_logged"] for r in mine], "o-", label=task)
        if all(r.get("success") is not None for r in mine):
            axes[2].plot(steps, [r["success"] for r in mine], "o-", label=task)
    for ax, title in zip(axes, ("held-out loss (unseen demos)", "training loss (last logged)",
                                "closed-loop success")):
        ax.set(xlabel="training steps", title=title)
        ax.set_xscale("log", base=2)
        ticks = sorted({r["steps"] for r in rows})
        ax.set_xticks(ticks, [str(t) for t in ticks])
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="+", type=Path, required=True, help="run folders (hold config.yaml, checkpoints/)")
    parser.add_argument("--held-out-dir", type=Path, required=True,
                        help="folder with a held-out file per task, named like the runs' training files")
    parser.add_argument("--success", type=Path, help="results JSON with per_task[task][steps].success")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--plot", type=Path)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = time.time()
    rows = [score_run(run, args.held_out_dir, args.batch_size) for run in args.runs]
    if args.success is not None:
        per_task = json.loads(args.success.read_text())["per_task"]
        for r in rows:
            cell = per_task.get(r["task"], {}).get(str(r["steps"]))
            r["success"] = None if cell is None else cell["success"]
    scored = [r for r in rows if r.get("success") is not None]
    summary = {}
    if len(scored) >= 3:
        loss = [r["checkpoints"][-1]["held_out_loss"] for r in scored]
        train_loss = [r["checkpoints"][-1]["training_loss_logged"] for r in scored]
        success = [r["success"] for r in scored]
        summary = {"policies": len(scored),
                   "spearman_held_out_loss_vs_success": round(spearman(loss, success), 3),
                   "spearman_training_loss_vs_success": round(spearman(train_loss, success), 3)}
        for task in sorted({r["task"] for r in scored}):
            mine = [r for r in scored if r["task"] == task]
            lowest = min(mine, key=lambda r: r["checkpoints"][-1]["held_out_loss"])
            summary[task] = {"lowest_held_out_loss_at_steps": lowest["steps"], "its_success": lowest["success"],
                             "best_success": max(r["success"] for r in mine)}
    out = {"what": "held-out behaviour-cloning loss of trained policies against their closed-loop success",
           "date": time.strftime("%Y-%m-%d"), "machine": f"{platform.processor() or platform.machine()}, "
           f"{args.threads} torch thread(s)", "seconds": round(time.time() - start, 1), "runs": rows,
           "summary": summary}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1))
    print(json.dumps(summary, indent=1))
    if args.plot is not None:
        plot(rows, args.plot)
    print(f"wrote {args.json}" + (f" and {args.plot}" if args.plot else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
