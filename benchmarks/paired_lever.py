"""One recipe change against the recipe, trial by trial, on every task and evaluation seed.

Each side is one or more evaluation JSONs (``prism eval --json`` reports or the eval.json files that
``prism experiment grid`` writes), given as path patterns with ``{task}``; their trials are pooled
and split by evaluation seed, so a grid evaluated on ``--eval-seeds 1 0`` and two separate
``prism eval --seeds 0`` / ``--seeds 1`` reports line up. For every task and evaluation seed (and
all seeds pooled) it writes both sides' success with a 95 % Wilson interval, the trials that failed
with a memory error, and the exact McNemar test on the trial seeds both ran; plus the mean over
tasks, and a bar plot beside the JSON.

    python benchmarks/paired_lever.py --tasks RetrieveFruit RetrieveOil \\
        --base "grid/runs/{task}-lite-prism-seed0/eval/eval.json" "evals/prism-{task}-seed1.json" \\
        --new "shift/runs/{task}-lite-prism-seed0/eval/eval.json" \\
        --base-label lite_switches --new-label "+ random shift 0.05" \\
        --seed-names 1=validation 0=test --json benchmarks/results/random_shift_lite8.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from prism.evaluation.compare import mcnemar_exact_p, wilson_interval  # noqa: E402
from prism.evaluation.report import write_json  # noqa: E402
from prism.evaluation.runner import eval_seed_of  # noqa: E402


def load_trials(patterns: list[str], task: str) -> list[dict]:
    """Every finished trial of ``task`` in the files the patterns name (a trial seed once: reports of one
    policy may overlap). The same trial seed run by two policies (two training seeds) is refused: it
    would be counted once, for whichever file came first."""
    trials: dict[int, dict] = {}
    policy_of: dict[int, tuple[str, Path]] = {}
    for pattern in patterns:
        path = Path(pattern.format(task=task))
        if not path.is_file():
            raise SystemExit(f"error: {path} not found (pattern {pattern!r}, task {task})")
        data = json.loads(path.read_text())
        tasks, checkpoint = data.get("tasks", {}), os.path.normpath(str(data.get("checkpoint", "")))
        if task not in tasks:
            raise SystemExit(f"error: {path} has no evaluation of {task} (it has {sorted(tasks)})")
        for trial in tasks[task]["per_trial"]:
            if trial.get("error") is None:
                seed = int(trial["seed"])
                earlier = policy_of.setdefault(seed, (checkpoint, path))
                if earlier[0] != checkpoint:
                    raise SystemExit(f"error: trial seed {seed} of {task} was run by two policies ({earlier[0]} in "
                                     f"{earlier[1]}, {checkpoint} in {path}); compare one training seed at a time")
                trials.setdefault(seed, trial)
    return list(trials.values())


def summary(trials: list[dict]) -> dict:
    k = sum(bool(t["success"]) for t in trials)
    lo, hi = wilson_interval(k, len(trials))
    return {"success": k / len(trials) if trials else None, "successes": k, "trials": len(trials),
            "memory_failures": sum(1 for t in trials if not t["success"] and t.get("memory_error")),
            "reached_decision": sum(bool(t.get("reached_decision")) for t in trials), "wilson95": [lo, hi]}


def paired(new: list[dict], base: list[dict]) -> dict:
    a = {t["seed"]: bool(t["success"]) for t in new}
    b = {t["seed"]: bool(t["success"]) for t in base}
    both = sorted(set(a) & set(b))
    only_new = sum(a[s] and not b[s] for s in both)
    only_base = sum(b[s] and not a[s] for s in both)
    return {"paired_trials": len(both), "only_new": only_new, "only_base": only_base,
            "p_value": mcnemar_exact_p(only_new, only_base)}


def compare(tasks: list[str], base: list[str], new: list[str]) -> dict:
    sides = {t: {"base": load_trials(base, t), "new": load_trials(new, t)} for t in tasks}
    seeds = sorted({eval_seed_of(tr["seed"]) for t in tasks for side in sides[t].values() for tr in side})
    out = {}
    for name, chosen in [(f"seed{s}", {s}) for s in seeds] + [("pooled", set(seeds))]:
        rows = {}
        for t in tasks:
            pick = {k: [tr for tr in v if eval_seed_of(tr["seed"]) in chosen] for k, v in sides[t].items()}
            if not pick["base"] or not pick["new"]:
                continue
            rows[t] = {"new": summary(pick["new"]), "base": summary(pick["base"]),
                       "paired": paired(pick["new"], pick["base"])}
        if len(rows) == len(tasks):
            rows["mean"] = {k: sum(rows[t][k]["success"] for t in tasks) / len(tasks) for k in ("new", "base")}
        out[name] = rows
    return out


def plot(result: dict, tasks: list[str], labels: dict[str, str], seed_names: dict[str, str], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    # the evaluation seeds both sides ran on every task (one side may have more)
    names = [n for n in result if n != "pooled" and all(t in result[n] for t in tasks)] or ["pooled"]
    fig, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 4), sharey=True, squeeze=False)
    for ax, name in zip(axes[0], names):
        rows = result[name]
        x = np.arange(len(tasks) + 1)
        for i, side in enumerate(("base", "new")):
            vals = [rows[t][side]["success"] for t in tasks] + [rows.get("mean", {}).get(side, 0.0)]
            err = np.array([[rows[t][side]["success"] - rows[t][side]["wilson95"][0] for t in tasks] + [0.0],
                            [rows[t][side]["wilson95"][1] - rows[t][side]["success"] for t in tasks] + [0.0]])
            err = err.clip(min=0.0)    # a Wilson bound at 0 or 1 can land a rounding error past the point
            ax.bar(x + (i - 0.5) * 0.38, vals, 0.38, yerr=err, capsize=2, label=labels[side])
        ax.set_xticks(x, [t.replace("WashAndReturnTo", "WashTo") for t in tasks] + ["mean"],
                      rotation=40, ha="right", fontsize=8)
        trials = rows[tasks[0]]["new"]["trials"]
        ax.set_title(f"{seed_names.get(name, name)} ({trials} trials a task)", fontsize=10)
    axes[0][0].set_ylabel("success (95% Wilson)")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--tasks", nargs="+", required=True)
    ap.add_argument("--base", nargs="+", required=True, help="the recipe's evaluation JSONs ({task} pattern)")
    ap.add_argument("--new", nargs="+", required=True, help="the changed recipe's evaluation JSONs ({task} pattern)")
    ap.add_argument("--base-label", default="recipe")
    ap.add_argument("--new-label", default="changed recipe")
    ap.add_argument("--seed-names", nargs="*", default=[], metavar="SEED=NAME",
                    help="names for evaluation seeds in the plot, e.g. 1=validation 0=test")
    ap.add_argument("--note", default="", help="what was compared, machine and date (stored in the JSON)")
    ap.add_argument("--json", type=Path, required=True, help="where to write the result (the plot goes beside, .png)")
    args = ap.parse_args(argv)
    seed_names = {}
    for item in args.seed_names:
        seed, _, name = item.partition("=")
        seed_names[f"seed{seed}"] = f"evaluation seed {seed} ({name})" if name else f"evaluation seed {seed}"
    result = compare(args.tasks, args.base, args.new)
    labels = {"base": args.base_label, "new": args.new_label}
    out = {"note": args.note, "labels": labels, "base": args.base, "new": args.new, "tasks": args.tasks,
           "evaluations": result}
    write_json(args.json, out)
    plot(result, args.tasks, labels, seed_names, args.json.with_suffix(".png"))
    for name, rows in result.items():
        cells = ", ".join(f"{t} {rows[t]['new']['success']:.2f}/{rows[t]['base']['success']:.2f}"
                          f" (p {rows[t]['paired']['p_value']:.2g})" for t in args.tasks if t in rows)
        mean = rows.get("mean")
        print(f"{seed_names.get(name, name)}: {cells}"
              + (f"; mean {mean['new']:.3f} against {mean['base']:.3f}" if mean else ""))
    print(f"wrote {args.json} and {args.json.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
