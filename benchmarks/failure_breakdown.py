"""Where closed-loop trials fail: at the memory-dependent choice, or elsewhere (manipulation).

Each ReMemBench task latches milestones per trial; some of them mark a memory error: the wrong
drawer, saucer or spot, a burner turned off (or a vegetable added) too early or too late, a door
shut with items left, a reach for one more item when none were left. This sorts a policy's failed
trials by them and bounds what a perfect memory of the cue could add:

    success with perfect memory <= (successes + failed trials with a memory error) / trials

That is an upper bound, generous to memory: it assumes every trial that erred in memory would have
succeeded had it chosen right (trials that chose right fail too, e.g. at the grasp), and it counts
failures before the decision, or after a right choice, as not memory's (a policy that stalls may
also lack the phase of its task, which a memory could hold; this does not bound that).

Evaluations since 2026-12-21 count them trial by trial (``memory_failures``, ``prism eval``'s "failed in
memory" column; the flags are each task's ``MEMORY_ERRORS``), as does this script from a report's
per-trial milestones. From a cell's milestone counts alone (older grid results) they are bounded: the
flags of a task that exclude each other within a trial are summed, and CookMeatAndVegetable's burner
turned off at the wrong time counts only in trials that added the vegetable on time (``add_on_time``).

    python benchmarks/failure_breakdown.py benchmarks/results/switches_lite8.json#arms.switches.cells
    python benchmarks/failure_breakdown.py benchmarks/results/memory_stride4.json#cells --part test \\
        --where memory_stride=4 training_seed=0 --json out.json
    python benchmarks/failure_breakdown.py outputs/eval/prism.json      # a prism eval report, trial by trial

``FILE#a.b.c`` picks the list of cells at that key path (default: ``cells``, or a report's ``tasks``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

def memory_errors(task: str) -> tuple[tuple[str, ...], ...]:
    """The task's memory-error milestones (ReMemBench's MEMORY_ERRORS), in groups exclusive within a trial."""
    from remembench.registry import task_class

    return task_class(task).MEMORY_ERRORS


def _task_of(name: str) -> str:
    from remembench.registry import available_tasks

    base = name.split("-")[0]
    if base not in available_tasks():
        raise ValueError(f"unknown task {name!r}; known: {available_tasks()}")
    return base


def _flags(task: str) -> list[str]:
    return [f for group in memory_errors(task) for f in group]


def memory_failures_of_trials(task: str, per_trial: list[dict]) -> int:
    """Failed trials with at least one memory-error milestone, counted trial by trial."""
    flags = _flags(task)
    return sum(1 for t in per_trial if not t["success"] and any(t.get("milestones", {}).get(f) for f in flags))


def memory_failures_bound(task: str, milestones: dict[str, int], failed: int) -> int:
    """At most how many failed trials erred in memory, from a cell's milestone counts."""
    if not milestones:  # an older grid recorded none: any failure may have been memory's
        return failed
    missing = [f for f in _flags(task) if f not in milestones]
    if missing:
        raise ValueError(f"{task}: the milestone counts lack {missing}; they hold {sorted(milestones)}")
    groups = [sum(milestones[f] for f in group) for group in memory_errors(task)]
    bound = groups[0]
    if task == "CookMeatAndVegetable":  # a later burner error without a vegetable error: added on time
        bound += min(groups[1], milestones.get("add_on_time", groups[1]))
    else:
        bound += sum(groups[1:])
    return min(bound, failed)


def cell_breakdown(cell: dict) -> dict:
    task = _task_of(cell["task"])
    trials, successes = int(cell["trials"]), int(cell["successes"])
    failed = trials - successes
    exact = bool(cell.get("per_trial")) or cell.get("memory_failures") is not None
    if cell.get("memory_failures") is not None:  # counted by the evaluator, trial by trial
        memory = int(cell["memory_failures"])
    elif exact:
        memory = memory_failures_of_trials(task, cell["per_trial"])
    else:
        memory = memory_failures_bound(task, cell.get("milestones") or {}, failed)
    if not exact and not cell.get("milestones"):
        print(f"{cell['task']}: no milestones recorded; every failed trial is counted as memory's", file=sys.stderr)
    reached = cell.get("reached_decision")
    before = None if reached is None else trials - int(reached)
    return {"task": task, "trials": trials, "successes": successes, "failed": failed, "memory_failures": memory,
            "failed_before_decision": before, "exact": exact, "milestones_recorded": exact or bool(cell.get("milestones"))}


def pool(rows: list[dict]) -> list[dict]:
    """One row per task (cells of several seeds pooled), in first-seen order, with the bound."""
    out: dict[str, dict] = {}
    for r in rows:
        t = out.setdefault(r["task"], {"task": r["task"], "cells": 0, "trials": 0, "successes": 0, "failed": 0,
                                       "memory_failures": 0, "failed_before_decision": 0, "exact": True})
        t["cells"] += 1
        for k in ("trials", "successes", "failed", "memory_failures"):
            t[k] += r[k]
        t["failed_before_decision"] = (None if r["failed_before_decision"] is None or t["failed_before_decision"] is None
                                       else t["failed_before_decision"] + r["failed_before_decision"])
        t["exact"] = t["exact"] and r["exact"]
        t["milestones_recorded"] = t.get("milestones_recorded", True) and r["milestones_recorded"]
    for t in out.values():
        t["success"] = t["successes"] / t["trials"]
        t["perfect_memory_bound"] = (t["successes"] + t["memory_failures"]) / t["trials"]
        t["other_failures"] = t["failed"] - t["memory_failures"]
    return list(out.values())


def summarise(rows: list[dict]) -> dict:
    tasks = pool(rows)
    mean = lambda key: sum(t[key] for t in tasks) / len(tasks)  # noqa: E731 - the average over tasks
    return {"tasks": tasks, "mean_success": mean("success"), "mean_perfect_memory_bound": mean("perfect_memory_bound"),
            "failed": sum(t["failed"] for t in tasks), "memory_failures": sum(t["memory_failures"] for t in tasks)}


def markdown(summary: dict) -> str:
    lines = ["| task | success | failed | failed with a memory error | failed otherwise (of which before the "
             "decision) | success with perfect memory, at most |", "|---|---|---|---|---|---|"]
    for t in summary["tasks"]:
        before = "" if t["failed_before_decision"] is None else f" ({t['failed_before_decision']})"
        mark = "" if t["exact"] else " (bound)" if t["milestones_recorded"] else " (no milestones: all)"
        lines.append(f"| {t['task']} | {t['success']:.2f} ({t['successes']}/{t['trials']}) | {t['failed']} | "
                     f"{t['memory_failures']}{mark} | {t['other_failures']}{before} | {t['perfect_memory_bound']:.2f} |")
    lines.append(f"| **mean over tasks** | {summary['mean_success']:.2f} | {summary['failed']} | "
                 f"{summary['memory_failures']} | {summary['failed'] - summary['memory_failures']} | "
                 f"**{summary['mean_perfect_memory_bound']:.2f}** |")
    return "\n".join(lines) + "\n"


def _at(data, path: str):
    for key in path.split("."):
        if not isinstance(data, dict) or key not in data:
            raise ValueError(f"no key {key!r} on the path {path!r}")
        data = data[key]
    return data


def load_cells(spec: str, part: str | None = None, where: dict[str, str] | None = None) -> list[dict]:
    """Cells from ``FILE[#key.path]``: a grid's results (``cells``), a prism eval report (``tasks``), or the list
    at the key path. ``part`` picks a sub-dict of each cell (e.g. ``test``), ``where`` keeps cells by field."""
    path, _, keys = spec.partition("#")
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    if keys:
        cells = _at(data, keys)
    elif "cells" in data:
        cells = data["cells"]
    elif "tasks" in data:  # a prism eval report: one entry per task, with its trials
        cells = list(data["tasks"].values())
    else:
        raise ValueError(f"{path}: neither grid cells nor a prism eval report; name the list with {path}#key.path")
    if isinstance(cells, dict):
        cells = list(cells.values())
    where = where or {}
    kept = [c for c in cells if all(str(c.get(k)) == v for k, v in where.items())]
    if not kept:
        raise ValueError(f"{spec}: no cells" + (f" with {where}" if where else ""))
    if part:
        kept = [{"task": c["task"], **c[part]} for c in kept]
    return kept


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("files", nargs="+", help="JSON files of cells, FILE or FILE#key.path")
    ap.add_argument("--part", help="the sub-dict of each cell to read (e.g. test, validation)")
    ap.add_argument("--where", nargs="*", default=[], metavar="FIELD=VALUE", help="keep only cells with these fields")
    ap.add_argument("--json", type=Path, help="write the breakdown here")
    ap.add_argument("--note", help="a line saved with the JSON (machine, date, what the cells are)")
    args = ap.parse_args(argv)
    where = {}
    for w in args.where:
        if "=" not in w:
            ap.error(f"--where takes FIELD=VALUE, got {w!r}")
        k, v = w.split("=", 1)
        where[k] = v
    rows = [cell_breakdown(c) for spec in args.files for c in load_cells(spec, args.part, where)]
    summary = summarise(rows)
    print(markdown(summary), end="")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"what": __doc__.split("\n\n")[0], "note": args.note, "sources": args.files,
                                         "part": args.part, "where": where, **summary,
                                         "markdown": markdown(summary)}, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
