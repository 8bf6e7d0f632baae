"""How much batching the environments' forward passes moves closed-loop trials (docs/training.md).

Until 2026-12-21 ``prism eval`` (and the grid, scaling and quickstart evaluations) ran the
environments of a wave through the policy as one batch; now each runs alone (``--batched-inference``
keeps the old way). Each PAIR names two evaluations of one checkpoint on the same trial seeds,
``BATCHED,ALONE``: this script pairs their trials by seed and counts, per pair and in all, the
successes each way, the trials whose length differs and the trials that flip (succeed one way only),
with the exact McNemar p of the flips.

    python benchmarks/eval_batching_summary.py grid/runs/A/eval/eval.json,rebatch/A.json ... \\
        --json benchmarks/results/eval_batching_lite.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from prism.evaluation.compare import load_evaluation, mcnemar_exact_p, paired_difference  # noqa: E402
from prism.evaluation.report import write_json  # noqa: E402


def _task_result(path: str) -> tuple[str, dict]:
    ev = load_evaluation(path)
    if len(ev.tasks) != 1:
        raise ValueError(f"{path}: expected one task's evaluation, got {sorted(ev.tasks)}")
    return next(iter(ev.tasks.items()))


def compare_pair(batched: str, alone: str) -> dict:
    task, first = _task_result(batched)
    other, second = _task_result(alone)
    if other != task:
        raise ValueError(f"{batched} evaluates {task}, {alone} {other}: a pair is one checkpoint on one task")
    paired = paired_difference(first, second)  # flips on the shared trial seeds, with McNemar's p
    if not paired["paired_trials"]:
        raise ValueError(f"{batched} and {alone} share no trial seed: evaluate both on the same --seeds")
    a, b = ({int(t["seed"]): t for t in r["per_trial"] if t.get("error") is None} for r in (first, second))
    seeds = sorted(set(a) & set(b))
    return {"task": task, "batched": batched, "alone": alone, "trials": len(seeds),
            "successes_batched": sum(bool(a[s]["success"]) for s in seeds),
            "successes_alone": sum(bool(b[s]["success"]) for s in seeds),
            "other_length": sum(a[s]["steps"] != b[s]["steps"] for s in seeds),
            "only_batched": paired["only_first"], "only_alone": paired["only_second"], "p_value": paired["p_value"]}


def summarise(pairs: list[tuple[str, str]]) -> dict:
    rows = [compare_pair(b, a) for b, a in pairs]
    keys = ("trials", "successes_batched", "successes_alone", "other_length", "only_batched", "only_alone")
    total = {k: sum(r[k] for r in rows) for k in keys}
    total["p_value"] = mcnemar_exact_p(total["only_batched"], total["only_alone"])
    return {"pairs": rows, "total": total}


def markdown(result: dict) -> str:
    lines = ["| task | evaluation (batched) | success batched | success alone | other length | flips (only batched / only alone) | McNemar p |",
             "|---|---|---|---|---|---|---|"]
    for r in [*result["pairs"], {**result["total"], "task": "**all**", "batched": ""}]:
        n = r["trials"]
        lines.append(f"| {r['task']} | {r['batched']} | {r['successes_batched']}/{n} | {r['successes_alone']}/{n} | "
                     f"{r['other_length']}/{n} | {r['only_batched']} / {r['only_alone']} | {r['p_value']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("pairs", nargs="+", metavar="BATCHED,ALONE", help="two evaluation JSONs of one checkpoint")
    p.add_argument("--json", type=Path, help="write the summary here")
    p.add_argument("--note", help="saved with --json, e.g. the machine and date")
    args = p.parse_args(argv)
    pairs = []
    for spec in args.pairs:
        parts = spec.split(",")
        if len(parts) != 2:
            p.error(f"{spec!r}: give BATCHED,ALONE (two paths, one comma)")
        pairs.append((parts[0], parts[1]))
    result = summarise(pairs)
    print(markdown(result))
    if args.json:
        write_json(args.json, {"note": args.note, **result})
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
