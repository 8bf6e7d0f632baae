"""Collects the runs of "Three training seeds acting as one" (README) into one JSON and tables.

PRISM's three training seeds (lite_switches, 2000 steps, 50 perturbed demonstrations) were evaluated
as one policy (``prism eval A B C --ensemble mean|median``) in two ways, both listed in
docs/reproduce.md: RetrieveFruit, RetrieveOil and MicrowaveBreadsticks with ``prism eval`` on runs
that already existed (their single-seed cells are benchmarks/results/seed_selection_validation.json),
and every other task as ``prism experiment grid ... --seeds 0 1 2 --ensemble mean``. This script
reads both from the folder those commands wrote (``--outputs``, default ``outputs``) and writes:

- every ensemble row (prism.seed_ensembles.ensemble_row: the ensemble's test and validation success
  beside its members' mean, the member ``--select-on`` would choose, and the best member on test);
- the mean-versus-median choice on validation seed 1;
- the per-task table over every task with a PRISM ensemble, and the memoryless baseline's rows.

    python benchmarks/seed_ensembles_summary.py --outputs outputs \\
        --json benchmarks/results/seed_ensembles_validation.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from prism.evaluation.report import write_json  # noqa: E402
from prism.seed_ensembles import ensemble_markdown, ensemble_row  # noqa: E402

# the tasks whose members were evaluated one by one before the grid had --ensemble: where each
# training seed's run lives under the outputs folder (docs/reproduce.md)
EVALUATED_TASKS = ("RetrieveFruit", "RetrieveOil", "MicrowaveBreadsticks")
REDUCTIONS = ("mean", "median")
# grids run with --ensemble mean, in the order of the README's tables
GRIDS = {"cook": "CookMeat", "bowls": "RelocateBowls", "rest3": "WashAndReturnToContainer, "
         "WashAndReturnToOriginalSpot, CookMeatAndVegetable", "nomem": "RetrieveFruit, memoryless baseline",
         "nomem_oil": "RetrieveOil, memoryless baseline",
         "nomem3": "MicrowaveBreadsticks, WashAndReturnToContainer, memoryless baseline",
         "nomem_wros": "WashAndReturnToOriginalSpot, memoryless baseline",
         "nomem_cook": "CookMeat, memoryless baseline"}
TEST_SEED, VALIDATION_SEED = 0, 1


def member_runs(outputs: Path, task: str) -> list[Path]:
    if task == "MicrowaveBreadsticks":
        return [outputs / "sel" / "runs" / f"{task}-lite-prism-seed{s}" for s in range(3)]
    return [outputs / ("steps2000" if s == 0 else "seeds") / "runs" / f"{task}-lite-prism-seed{s}" for s in range(3)]


def _task_result(path: Path, task: str) -> dict:
    if not path.exists():
        raise SystemExit(f"{path} is missing: run the commands of docs/reproduce.md "
                         "('the three training seeds acting as one') first")
    return json.loads(path.read_text())["tasks"][task]


def _relative(x, outputs: Path):
    """Paths under the outputs folder written as outputs/..., so the JSON does not name this machine."""
    return json.loads(json.dumps(x).replace(str(outputs.resolve()), "outputs").replace(str(outputs), "outputs"))


def evaluated_rows(outputs: Path, selection: dict) -> list[dict]:
    rows = []
    for task in EVALUATED_TASKS:
        cells = sorted((c for c in selection["cells"] if c["task"] == task), key=lambda c: c["seed"])
        if [c["seed"] for c in cells] != [0, 1, 2]:
            raise SystemExit(f"{task}: the selection file has seeds {[c['seed'] for c in cells]}, expected 0, 1, 2")
        runs = member_runs(outputs, task)
        cells = [dict(c, checkpoint=str(runs[c["seed"]] / "policy")) for c in cells]
        for reduce in REDUCTIONS:
            test = _task_result(outputs / "ens" / f"{task}-{reduce}-seed{TEST_SEED}.json", task)
            val = _task_result(outputs / "ens" / f"{task}-{reduce}-seed{VALIDATION_SEED}.json", task)
            row = ensemble_row(task, "prism", cells, reduce, test, {**val, "seeds": [VALIDATION_SEED]})
            row["per_trial"] = [{k: t[k] for k in ("seed", "success", "steps")} for t in test["per_trial"]]
            row["validation"]["milestones"] = val["milestones"]
            rows.append(row)
    return rows


def grid_rows(outputs: Path) -> tuple[list[dict], dict]:
    rows, grids = [], {}
    for name, what in GRIDS.items():
        path = outputs / name / "results.json"
        if not path.exists():
            raise SystemExit(f"{path} is missing: run the grid commands of docs/reproduce.md first")
        grid = json.loads(path.read_text())
        if not grid.get("ensembles"):
            raise SystemExit(f"{path} has no ensembles: rerun its command with --ensemble mean (resumes)")
        for row in grid["ensembles"]:
            rows.append(row | {"grid": f"outputs/{name}"})
        grids[name] = {"what": what, "select_on": grid["select_on"], "cells": grid["cells"],
                       "markdown": grid["markdown"]}
    return rows, grids


def reduction_choice(rows: list[dict]) -> dict:
    """Mean against median on the validation seed, over the tasks that ran both."""
    both = [r["task"] for r in rows if r["reduce"] == "median"]
    score = {red: sum(r["validation"]["success"] for r in rows if r["reduce"] == red and r["task"] in both)
             / len(both) for red in REDUCTIONS}
    return {"tasks": both, "validation_success": {k: round(v, 4) for k, v in score.items()},
            "chosen": max(REDUCTIONS, key=lambda k: (score[k], k == "mean"))}


def self_check(outputs: Path) -> dict | None:
    """An ensemble of one policy with itself must repeat that policy's trials exactly."""
    path = outputs / "ens" / f"RetrieveFruit-self-seed{VALIDATION_SEED}.json"
    single = member_runs(outputs, "RetrieveFruit")[0] / "eval" / "eval.json"
    if not (path.exists() and single.exists()):
        return None
    same, alone = _task_result(path, "RetrieveFruit"), _task_result(single, "RetrieveFruit")
    return {"what": "an ensemble of the seed-0 RetrieveFruit policy with itself, validation seed 1, "
                    "against that policy alone",
            "ensemble_successes": same["successes"], "single_successes": alone["successes"],
            "identical_trials": same["per_trial"] == alone["per_trial"] and same["gate_trace"] == alone["gate_trace"]}


def margin_markdown(prism: list[dict], memoryless: list[dict]) -> str:
    """Memory's margin on test, per task with both ensembles: ensemble against ensemble, and one
    seed on average against one seed on average (the same three trainings per policy)."""
    base = {r["task"]: r for r in memoryless}
    both = [r for r in prism if r["task"] in base]
    if not both:
        return ""
    lines = ["| task | PRISM ensemble | memoryless ensemble | **margin, ensembles** | PRISM mean seed "
             "| memoryless mean seed | margin, one seed |", "|---" * 7 + "|"]
    sums = [0.0] * 6
    for r in both:
        b = base[r["task"]]
        vals = [r["success"], b["success"], r["success"] - b["success"], r["mean_member_success"],
                b["mean_member_success"], r["mean_member_success"] - b["mean_member_success"]]
        sums = [a + v for a, v in zip(sums, vals)]
        lines.append(f"| {r['task']} | {vals[0]:.2f} ({r['successes']}/{r['trials']}) | {vals[1]:.2f} "
                     f"({b['successes']}/{b['trials']}) | **{vals[2]:+.2f}** | {vals[3]:.2f} | {vals[4]:.2f} "
                     f"| {vals[5]:+.2f} |")
    m = [v / len(both) for v in sums]
    lines.append(f"| **mean over {len(both)} tasks** | {m[0]:.2f} | {m[1]:.2f} | **{m[2]:+.2f}** | {m[3]:.2f} "
                 f"| {m[4]:.2f} | {m[5]:+.2f} |")
    return "\n".join(lines)


def _cpu() -> str:
    import os
    import platform

    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--outputs", type=Path, default=Path("outputs"), help="the folder docs/reproduce.md wrote")
    ap.add_argument("--selection", type=Path, default=ROOT / "benchmarks/results/seed_selection_validation.json",
                    help="single-seed cells of the tasks evaluated one by one")
    ap.add_argument("--json", type=Path, help="write everything here")
    ap.add_argument("--date", default=str(__import__("datetime").date.today()), help="when the runs ran (default: today)")
    ap.add_argument("--machine", default=_cpu(), help="where the runs ran, recorded in the JSON (default: this CPU)")
    args = ap.parse_args(argv)

    rows = evaluated_rows(args.outputs, json.loads(args.selection.read_text()))
    choice = reduction_choice(rows)
    more, grids = grid_rows(args.outputs)
    chosen = [r for r in rows if r["reduce"] == choice["chosen"]] + more
    prism = [r for r in chosen if r["policy"] == "prism"]
    memoryless = [r for r in chosen if r["policy"] != "prism"]
    tasks = [r["task"] for r in prism]
    if len(set(tasks)) != len(tasks):
        raise SystemExit(f"two PRISM ensembles of one task: {tasks}")
    out = {
        "what": "PRISM's three training seeds (lite_switches, 2000 steps, 50 demonstrations perturbed 0.15) acting "
                "as one policy (prism eval A B C --ensemble; each member streams its own memory and is fed the "
                "executed action; chunks combined elementwise at every call), 20 trials on validation seed 1 "
                "and 20 on test seed 0 per task; the reduction chosen on validation seed 1",
        "date": args.date, "machine": args.machine,
        "how": "docs/reproduce.md, 'the three training seeds acting as one'; this file: "
               "python benchmarks/seed_ensembles_summary.py --outputs outputs --json <this file>",
        "reduction_choice": choice,
        "sanity_check": self_check(args.outputs),
        "ensembles": _relative(rows + more, args.outputs),
        "tasks_with_prism_ensembles": tasks,
        "markdown": {"prism": ensemble_markdown(prism),
                     "memoryless": ensemble_markdown(memoryless),
                     "memory_margin": margin_markdown(prism, memoryless),
                     **{f"evaluated_{red}": ensemble_markdown([r for r in rows if r["reduce"] == red])
                        for red in REDUCTIONS}},
        "grids": _relative(grids, args.outputs),
    }
    print(f"reduction chosen on validation seed {VALIDATION_SEED}: {choice}")
    print(out["markdown"]["prism"])
    print(out["markdown"]["memoryless"])
    print(out["markdown"]["memory_margin"])
    if args.json:
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
