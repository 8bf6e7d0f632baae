"""Sharper frozen features on all eight lite tasks: ``patch4x8`` against ``patch4`` (README).

``patch4`` pools each quarter of a 128 x 128 camera image to 4 x 4 RGB (an 8 x 8 image per camera);
``patch4x8`` pools it to 8 x 8 (a 16 x 16 image) at the same 4 tokens, so a step costs about the
same. The question is whether the manipulation failures (RelocateBowls' first bowl,
MicrowaveBreadsticks' door, RetrieveFruit's grasp) are the features' resolution.

The ``patch4x8`` runs are one grid (``--seeds 0 --eval-seeds 1 0``, docs/reproduce.md), and any grid of
more training seeds (listed in a second table beside ``patch4``'s seeds); their trials are split back into validation seed 1 and test seed 0 from each run's ``eval/eval.json``. The
``patch4`` numbers are the same recipe's three training seeds, read from the committed results of
the seed studies (``seed_selection_validation.json`` for RetrieveFruit, RetrieveOil and
MicrowaveBreadsticks, the grids in ``seed_ensembles_validation.json`` for the rest): training seed
0 is the paired comparison (same data order, only the features differ), the three-seed mean says
how far one seed moves.

    python benchmarks/feature_sharpness_summary.py --grid outputs/px8 outputs/px8_cmv \\
        --json benchmarks/results/patch4x8_lite8.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from prism.evaluation.report import write_json  # noqa: E402
from prism.evaluation.runner import eval_seed_of  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
TASKS = ("RetrieveFruit", "RetrieveOil", "MicrowaveBreadsticks", "CookMeat", "RelocateBowls",
         "WashAndReturnToContainer", "WashAndReturnToOriginalSpot", "CookMeatAndVegetable")
TEST_SEED, VALIDATION_SEED = 0, 1


def split_by_eval_seed(task_result: dict) -> dict[int, dict]:
    """One evaluation over several seeds, back into one {successes, trials, milestones} per seed."""
    out: dict[int, dict] = {}
    for t in task_result["per_trial"]:
        s = out.setdefault(eval_seed_of(t["seed"]), {"successes": 0, "trials": 0, "milestones": {}})
        s["trials"] += 1
        s["successes"] += bool(t["success"])
        for name, hit in (t.get("milestones") or {}).items():
            s["milestones"][name] = s["milestones"].get(name, 0) + bool(hit)
    for s in out.values():
        s["success"] = round(s["successes"] / s["trials"], 4)
    return out


def baseline_cells(selection: dict, ensembles: dict) -> dict[str, dict[int, dict]]:
    """patch4 PRISM cells, task -> training seed -> {test, validation} successes out of trials."""
    cells = list(selection["cells"])
    for grid in ensembles["grids"].values():
        cells += grid["cells"]
    out: dict[str, dict[int, dict]] = {}
    for c in cells:
        if c["policy"] != "prism" or "validation" not in c:
            continue
        if c["seed"] in out.setdefault(c["task"], {}):
            raise SystemExit(f"two patch4 cells for {c['task']} seed {c['seed']}")
        out[c["task"]][c["seed"]] = {"test": c["successes"] / c["trials"],
                                     "validation": c["validation"]["successes"] / c["validation"]["trials"]}
    return out


def sharp_cells(grids: list[Path]) -> dict[str, dict[int, dict]]:
    """patch4x8 PRISM cells of every grid, task -> training seed -> {test, validation}."""
    out: dict[str, dict[int, dict]] = {}
    for grid in grids:
        results = json.loads((grid / "results.json").read_text())
        if results.get("encoder_id") != "patch4x8":
            raise SystemExit(f"{grid}/results.json was run with encoder {results.get('encoder_id')!r}, not patch4x8")
        for c in results["cells"]:
            if c["policy"] != "prism":
                continue
            run = grid / "runs" / f"{c['task']}-lite-prism-seed{c['seed']}"
            seeds = split_by_eval_seed(json.loads((run / "eval" / "eval.json").read_text())["tasks"][c["task"]])
            if set(seeds) != {TEST_SEED, VALIDATION_SEED}:
                raise SystemExit(f"{run}: evaluated on seeds {sorted(seeds)}, expected {VALIDATION_SEED} and {TEST_SEED}")
            if c["seed"] in out.setdefault(c["task"], {}):
                raise SystemExit(f"two patch4x8 runs of {c['task']} training seed {c['seed']}")
            out[c["task"]][c["seed"]] = {"test": seeds[TEST_SEED], "validation": seeds[VALIDATION_SEED]}
    return out


def seeds_markdown(sharp: dict[str, dict[int, dict]], base: dict[str, dict[int, dict]]) -> str:
    """Every training seed of the tasks run with more than seed 0, both feature sets side by side."""
    lines = ["| task | features | training seed | test | validation |", "|---" * 5 + "|"]
    for task in [t for t in TASKS if len(sharp.get(t, {})) > 1]:
        for seed, cell in sorted(sharp[task].items()):
            t, v = cell["test"], cell["validation"]
            lines.append(f"| {task} | patch4x8 | {seed} | {t['success']:.2f} ({t['successes']}/{t['trials']}) "
                         f"| {v['success']:.2f} ({v['successes']}/{v['trials']}) |")
        for seed, cell in sorted(base[task].items()):
            lines.append(f"| {task} | patch4 | {seed} | {cell['test']:.2f} | {cell['validation']:.2f} |")
    return "\n".join(lines) if len(lines) > 2 else ""


AVERAGED = ("sharp_test", "base0_test", "base_mean_test", "sharp_val", "base0_val", "base_mean_val")


def markdown(rows: list[dict], mean: dict) -> str:
    head = ("| task | patch4x8, seed 0: test | patch4, seed 0: test | patch4, 3-seed mean: test "
            "| patch4x8, seed 0: validation | patch4, seed 0: validation | patch4, 3-seed mean: validation |")
    lines = [head, "|---" * 7 + "|"]
    for r in rows:
        st, sv = r["patch4x8"]["test"], r["patch4x8"]["validation"]
        lines.append(f"| {r['task']} | **{st['success']:.2f}** ({st['successes']}/{st['trials']}) | {r['base0_test']:.2f} "
                     f"| {r['base_mean_test']:.2f} | **{sv['success']:.2f}** ({sv['successes']}/{sv['trials']}) "
                     f"| {r['base0_val']:.2f} | {r['base_mean_val']:.2f} |")
    lines.append(f"| **average over {len(rows)} tasks** | **{mean['sharp_test']:.2f}** | {mean['base0_test']:.2f} "
                 f"| {mean['base_mean_test']:.2f} | **{mean['sharp_val']:.2f}** | {mean['base0_val']:.2f} "
                 f"| {mean['base_mean_val']:.2f} |")
    return "\n".join(lines)


def summarise(grids: list[Path], selection: dict, ensembles: dict) -> dict:
    base, every_seed = baseline_cells(selection, ensembles), sharp_cells(grids)
    sharp = {task: seeds[0] for task, seeds in every_seed.items() if 0 in seeds}
    missing = [t for t in TASKS if t not in sharp]
    rows = []
    for task in [t for t in TASKS if t in sharp]:
        b = base.get(task, {})
        if sorted(b) != [0, 1, 2]:
            raise SystemExit(f"{task}: patch4 training seeds {sorted(b)} in the committed results, expected 0, 1, 2")
        s = sharp[task]
        rows.append({"task": task, "patch4x8": s,
                     "sharp_test": s["test"]["success"], "sharp_val": s["validation"]["success"],
                     "base0_test": b[0]["test"], "base0_val": b[0]["validation"],
                     "base_mean_test": round(sum(v["test"] for v in b.values()) / 3, 4),
                     "base_mean_val": round(sum(v["validation"] for v in b.values()) / 3, 4),
                     "patch4_seeds": b})
    average = {k: round(sum(r[k] for r in rows) / len(rows), 4) for k in AVERAGED} if rows else {}
    more = {task: {str(seed): cell for seed, cell in sorted(seeds.items()) if seed != 0}
            for task, seeds in every_seed.items() if set(seeds) - {0}}
    return {"rows": rows, "tasks_missing": missing, "average": average, "markdown": markdown(rows, average) if rows else "",
            "more_training_seeds": more, "markdown_seeds": seeds_markdown(every_seed, base)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=Path, nargs="+", required=True,
                    help="the patch4x8 grids' --out folders (training seed 0 of every task, and any more seeds)")
    ap.add_argument("--selection", type=Path, default=RESULTS / "seed_selection_validation.json")
    ap.add_argument("--ensembles", type=Path, default=RESULTS / "seed_ensembles_validation.json")
    ap.add_argument("--json", type=Path, help="write the summary here")
    ap.add_argument("--date", default=str(__import__("datetime").date.today()))
    ap.add_argument("--machine", default="", help="where the patch4x8 grid ran")
    args = ap.parse_args(argv)
    summary = summarise(args.grid, json.loads(args.selection.read_text()), json.loads(args.ensembles.read_text()))
    out = {"what": "PRISM (lite_switches, 2000 steps, 50 demonstrations perturbed 0.15, training seed 0) on patch4x8 "
                   "features against patch4, 20 trials on validation seed 1 and 20 on test seed 0 per task",
           "date": args.date, "machine": args.machine,
           "how": "docs/reproduce.md, 'sharper features on all eight lite tasks'; this file: "
                  "python benchmarks/feature_sharpness_summary.py --grid outputs/px8 outputs/px8_cmv --json <this file>",
           **summary}
    print(out["markdown"])
    print(out["markdown_seeds"])
    if summary["tasks_missing"]:
        print(f"not in the grid yet: {', '.join(summary['tasks_missing'])}")
    if args.json:
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
