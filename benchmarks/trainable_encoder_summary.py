"""A trainable CNN against frozen ``patch4`` features, paired on the same demonstrations (docs/results.md).

Is the manipulation that PRISM fails after a correct memory decision (RetrieveFruit's grasp,
MicrowaveBreadsticks' door) limited by the frozen features? Each task's demonstrations are collected
once at 64 px; ``lite_switches`` (``patch4`` features) and ``lite_switches_cnn`` (the policy encodes
the pixels itself, end to end) train on them with the same training seed, and each policy is
evaluated on validation seed 1 and test seed 0. The folder layout (docs/reproduce.md has the commands):

    ROOT/runs/<Task>-<arm>/                   prism train ... output_dir=ROOT/runs name=<Task>-<arm>
    ROOT/eval/<Task>-<arm>-seed<S>[-<tag>]/eval.json    prism eval ... --seeds S (a tag: another setting)

    python benchmarks/trainable_encoder_summary.py outputs/cnn --json benchmarks/results/trainable_cnn.json
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from prism.evaluation.report import write_json  # noqa: E402

ARMS = ("patch4", "cnn")
FINAL_LOGS = 5  # the final training loss is the mean of the last five logged values (100 steps)
ROLES = {1: "validation", 0: "test"}
EVAL_DIR = re.compile(r"^(?P<task>[A-Za-z]+)-(?P<arm>[a-z0-9]+)-seed(?P<seed>\d+)(?:-(?P<tag>[a-z0-9]+))?$")


def training_row(run: Path) -> dict:
    """What the training run says about itself: its size, last loss and throughput."""
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    if not metrics:
        raise ValueError(f"{run / 'metrics.jsonl'} is empty: the run has not logged a step yet")
    info = json.loads((run / "run_info.json").read_text())
    last = metrics[-FINAL_LOGS:]  # one logged batch alone is noisy
    return {"run": str(run), "parameters": info["parameters"], "steps": last[-1]["step"],
            "final_loss": round(statistics.mean(m["loss"] for m in last), 4),
            "timesteps_per_s": round(statistics.median(m["timesteps_per_s"] for m in metrics), 1)}


def evaluations(root: Path) -> dict[tuple[str, str], list[dict]]:
    """(task, arm) -> every evaluation of that policy under ROOT/eval."""
    out: dict[tuple[str, str], list[dict]] = {}
    for f in sorted((root / "eval").glob("*/eval.json")):
        m = EVAL_DIR.match(f.parent.name)
        if m is None:
            raise ValueError(f"{f.parent} is not named <Task>-<arm>-seed<S>[-<tag>]")
        task, seed = m["task"], int(m["seed"])
        result = json.loads(f.read_text())["tasks"][task]
        out.setdefault((task, m["arm"]), []).append({
            "eval_seed": seed, "role": ROLES.get(seed, "other"), "tag": m["tag"], "success": result["success"],
            "successes": result["successes"], "trials": result["trials"],
            "milestones": result.get("milestones") or {}})
    return out


def summarize(root: Path) -> dict:
    evals = evaluations(root)
    cells = []
    for run in sorted((root / "runs").iterdir()):
        task, _, arm = run.name.rpartition("-")
        if arm not in ARMS or not (run / "metrics.jsonl").exists():
            continue
        cells.append({"task": task, "arm": arm, **training_row(run), "evaluations": evals.get((task, arm), [])})
    return {"what": __doc__.split("\n\n")[0], "root": str(root), "cells": cells, "markdown": markdown(cells)}


def _cell(evals: list[dict], role: str) -> str:
    found = [e for e in evals if e["role"] == role and e["tag"] is None]
    if not found:
        return "not run"
    e = found[0]
    return f"{e['success']:.2f} ({e['successes']}/{e['trials']})"


def markdown(cells: list[dict]) -> str:
    lines = ["| task | encoder | validation (seed 1) | test (seed 0) | final training loss (last 100 steps) | "
             "supervised timesteps/s |",
             "|---|---|---|---|---|---|"]
    for c in cells:
        lines.append(f"| {c['task']} | {c['arm']} | {_cell(c['evaluations'], 'validation')} | "
                     f"{_cell(c['evaluations'], 'test')} | {c['final_loss']:.3f} | {c['timesteps_per_s']:.0f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", type=Path, help="the folder with runs/ and eval/")
    p.add_argument("--json", type=Path, required=True, help="where to write the summary")
    args = p.parse_args(argv)
    data = summarize(args.root)
    write_json(args.json, data)
    print(data["markdown"])
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
