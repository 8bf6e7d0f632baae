"""Put closed-loop evaluations side by side, with how sure each number is.

    prism compare base=runs/a/eval/eval.json new=runs/b/eval/eval.json [--json PATH] [--plot PNG]

Each EVAL is an evaluation's JSON (``prism eval --json``, or the eval.json that ``prism experiment``
and ``prism quickstart`` write) or a folder holding its eval.json, optionally named ``LABEL=EVAL``.
For every task the evaluations share the table gives each one's success with its trial count and
a 95% Wilson interval, the trials that reached the memory-dependent decision, and where trials
stopped (the task's progress milestones). Every later evaluation of a task is also compared with
the first one on the same evaluation seeds and variant (``prism eval`` runs the same scenes for the same
``--seeds``, so validation and test evaluations are each compared among themselves): on the trial
seeds both ran, pairs where only one of the two succeeded are counted and an exact two-sided
McNemar test says how often chance alone would split them that unevenly. With 20 trials a
Wilson interval reaches up to +-0.2; a difference the test puts at p > 0.05 is not told apart from noise.
``--plot`` draws the same rows: one panel per task, each evaluation's success with its interval.
One label may name evaluations of different tasks (one policy evaluated a task at a time, e.g.
``prism=a/RetrieveOil.json prism=a/CookMeat.json``): its rows share the name and the last table gives
its mean over all of them; the same label twice on one task is refused.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

from .report import write_json
from .runner import eval_seed_of

Z95 = 1.959964  # two-sided 95% normal quantile


class CompareError(ValueError):
    """An EVAL argument that cannot be read as an evaluation."""


@dataclass
class Evaluation:
    label: str
    path: Path
    policy: str
    checkpoint: str
    tasks: dict[str, dict]  # task -> RolloutResult.to_dict()


def load_evaluation(spec: str) -> Evaluation:
    """``LABEL=PATH`` or ``PATH``: an evaluation JSON, or a folder with eval.json (the label defaults to PATH)."""
    label, sep, given = spec.partition("=")
    if not sep or not label or Path(spec).exists():  # a path may itself contain "="
        label, given = spec, spec
    path = Path(given)
    if path.is_dir():
        path = path / "eval.json"
    if not path.is_file():
        raise CompareError(f"{spec}: no evaluation at {path}; give the JSON that `prism eval --json` wrote, "
                           "or the folder holding an eval.json (LABEL=PATH to name it)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CompareError(f"{path} is not valid JSON ({e}): a truncated or overwritten file? rerun the "
                           "evaluation that wrote it") from None
    tasks = data.get("tasks") if isinstance(data, dict) else None
    if not isinstance(tasks, dict) or not tasks:
        raise CompareError(f"{path} is not an evaluation: it has no 'tasks' results (expected the JSON that "
                           "`prism eval --json` writes)")
    for task, r in tasks.items():
        missing = [k for k in ("successes", "trials") if k not in r]
        if missing:
            raise CompareError(f"{path}: task {task!r} lacks {', '.join(missing)}; was it written by prism eval?")
    return Evaluation(label, path, str(data.get("policy", "")), str(data.get("checkpoint", "")), tasks)


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion; (nan, nan) without trials. Unlike
    p +- z*sqrt(p(1-p)/n) it stays inside [0, 1] and is not empty at 0/20 or 20/20."""
    if trials <= 0:
        return float("nan"), float("nan")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact_p(only_first: int, only_second: int) -> float:
    """Two-sided exact McNemar test: the chance of a split of the discordant pairs at least this
    uneven if either policy were equally likely to be the one that succeeds."""
    n = only_first + only_second
    if n == 0:
        return 1.0
    k = min(only_first, only_second)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def _trial_outcomes(result: dict) -> dict[int, bool]:
    """Trial seed -> success, for the trials that completed (a crashed trial has no outcome)."""
    return {int(t["seed"]): bool(t["success"]) for t in result.get("per_trial", []) if t.get("error") is None}


def paired_difference(first: dict, second: dict) -> dict:
    """``second`` against ``first`` on one task: the difference in success, and on their shared trial seeds
    the pairs where only one succeeded with the exact McNemar p (None when they share no seed)."""
    diff = {"difference": second["successes"] / second["trials"] - first["successes"] / first["trials"]
            if first["trials"] and second["trials"] else float("nan")}
    a, b = _trial_outcomes(first), _trial_outcomes(second)
    shared = sorted(set(a) & set(b))
    if not shared:
        return {**diff, "paired_trials": 0, "only_first": None, "only_second": None, "p_value": None}
    only_first = sum(a[s] and not b[s] for s in shared)
    only_second = sum(b[s] and not a[s] for s in shared)
    return {**diff, "paired_trials": len(shared), "only_first": only_first, "only_second": only_second,
            "p_value": mcnemar_exact_p(only_first, only_second)}


def _row(ev: Evaluation, task: str) -> dict:
    r = ev.tasks[task]
    k, n = int(r["successes"]), int(r["trials"])
    lo, hi = wilson_interval(k, n)
    seeds = sorted({eval_seed_of(int(s)) for s in r.get("seeds", [])})
    return {"label": ev.label, "path": str(ev.path), "policy": ev.policy, "checkpoint": ev.checkpoint,
            "success": k / n if n else float("nan"), "successes": k, "trials": n, "interval95": [lo, hi],
            "reached_decision": r.get("reached_decision"), "memory_failures": r.get("memory_failures"),
            "eval_seeds": seeds,
            "milestones": dict(r.get("milestones") or {})}


def compare(evaluations: list[Evaluation]) -> dict:
    """Per task (in the order first met): every evaluation's row, and each later one against the first
    evaluation of that task on the same evaluation seeds."""
    seen: dict[tuple[str, str], Evaluation] = {}  # a label may span tasks (one policy, a file per task), not repeat one
    for ev in evaluations:
        for task in ev.tasks:
            other = seen.setdefault((ev.label, task), ev)
            if other is not ev:
                raise CompareError(f"the label {ev.label!r} names two evaluations of {task} ({other.path} and "
                                   f"{ev.path}): name each one, LABEL=PATH")
    tasks: dict[str, dict] = {}
    for ev in evaluations:
        for task in ev.tasks:
            tasks.setdefault(task, {"rows": [], "against_first": []})
    for task, entry in tasks.items():
        having = [ev for ev in evaluations if task in ev.tasks]
        entry["rows"] = [_row(ev, task) for ev in having]
        first_on: dict[tuple, Evaluation] = {}  # (variant, evaluation seeds) -> the first evaluation run on them
        for ev, row in zip(having, entry["rows"]):
            first = first_on.setdefault((ev.tasks[task].get("variant"), *row["eval_seeds"]), ev)
            if first is not ev:
                entry["against_first"].append({"label": ev.label, "first": first.label, "eval_seeds": row["eval_seeds"],
                                               **paired_difference(first.tasks[task], ev.tasks[task])})
    by_label: dict[str, list[dict]] = {}  # label -> its task results, over every evaluation named so
    for ev in evaluations:
        by_label.setdefault(ev.label, []).extend(ev.tasks.values())
    means = {}
    for label, results in by_label.items():  # a label on several tasks: its mean over them, each task weighted once
        rates = [r["successes"] / r["trials"] for r in results if r["trials"]]
        if len(results) > 1 and rates:
            means[label] = {"mean_success": sum(rates) / len(rates), "tasks": len(rates)}
    return {"tasks": tasks, "means": means}


def _rate(k: int, n: int) -> str:
    return f"{k / n:.2f} ({k}/{n})" if n else "n/a"


def markdown(result: dict) -> str:
    lines: list[str] = []
    for task, entry in result["tasks"].items():
        rows = entry["rows"]
        lines += [f"### {task}", "", "| evaluation | success | 95% interval | reached decision | failed in memory | "
                                     "eval seeds |", "|---|---|---|---|---|---|"]
        for r in rows:
            lo, hi = r["interval95"]
            interval = "n/a" if math.isnan(lo) else f"{lo:.2f}-{hi:.2f}"
            reached = "n/a" if r["reached_decision"] is None else f"{r['reached_decision']}/{r['trials']}"
            seeds = " ".join(map(str, r["eval_seeds"])) or "n/a"
            # older evaluations did not count them
            memory = "n/a" if r["memory_failures"] is None else f"{r['memory_failures']}/{r['trials'] - r['successes']}"
            lines.append(f"| {r['label']} | {_rate(r['successes'], r['trials'])} | {interval} | {reached} | {memory} | "
                         f"{seeds} |")
        names: list[str] = []
        for r in rows:
            names += [m for m in r["milestones"] if m not in names]
        if names:
            lines += ["", "| evaluation | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
            for r in rows:
                cells = [f"{r['milestones'][m]}/{r['trials']}" if m in r["milestones"] else "n/a" for m in names]
                lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
        if entry["against_first"]:
            lines += ["", "| against the first on the same eval seeds | difference | paired trials | "
                          "only the first succeeded | only this one succeeded | exact McNemar p |",
                      "|---|---|---|---|---|---|"]
            for d in entry["against_first"]:
                if d["paired_trials"]:
                    paired = f"{d['paired_trials']} | {d['only_first']} | {d['only_second']} | {d['p_value']:.3f}"
                else:
                    paired = "0 (no shared trial seeds) | n/a | n/a | n/a"
                lines.append(f"| {d['label']} vs {d['first']} | {d['difference']:+.2f} | {paired} |")
        lines.append("")
    if result["means"]:
        lines += ["| evaluation | mean success over its tasks | tasks |", "|---|---|---|"]
        lines += [f"| {label} | {m['mean_success']:.2f} | {m['tasks']} |" for label, m in result["means"].items()]
        lines.append("")
    return "\n".join(lines)


def figure(result: dict):
    """One panel per task: a bar per evaluation (its success) with the 95% Wilson interval as error bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(result["tasks"].items())
    heights = [0.6 + 0.35 * len(entry["rows"]) for _, entry in tasks]
    fig, axes = plt.subplots(len(tasks), 1, figsize=(7.5, sum(heights) + 0.4), squeeze=False,
                             gridspec_kw={"height_ratios": heights})
    for ax, (task, entry) in zip(axes[:, 0], tasks):
        rows = entry["rows"][::-1]  # the first evaluation on top
        y = list(range(len(rows)))
        rate = [r["success"] for r in rows]
        lo = [r["success"] - r["interval95"][0] for r in rows]
        hi = [r["interval95"][1] - r["success"] for r in rows]
        ax.barh(y, rate, xerr=[lo, hi], color="tab:blue", alpha=0.8, capsize=3, ecolor="black")
        for yi, r in zip(y, rows):
            ax.text(1.02, yi, f"{r['successes']}/{r['trials']}", va="center", fontsize=8)
        ax.set_yticks(y, [r["label"] for r in rows], fontsize=8)
        ax.set_xlim(0, 1)
        ax.set_title(task, fontsize=10, loc="left")
    axes[-1, 0].set_xlabel("success (bars: 95% Wilson interval)")
    fig.tight_layout()
    return fig


def save_plot(result: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig = figure(result)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("evaluations", nargs="+", metavar="EVAL",
                   help="an evaluation JSON or a folder with eval.json, optionally LABEL=EVAL; per task, the "
                        "first one on each set of evaluation seeds is the one the others on those seeds are "
                        "compared with. A label may name one evaluation per task (its mean over them is reported)")
    p.add_argument("--json", type=Path, help="also write the comparison here")
    p.add_argument("--plot", type=Path, help="also draw the comparison here (PNG): success with its interval, "
                                             "one panel per task")
    p.add_argument("--note", help="free text saved with the --json comparison, e.g. the machine and date the "
                                  "evaluations ran on")


def run(args: argparse.Namespace) -> int:
    if args.note is not None and not args.json:
        raise SystemExit("prism compare: --note is saved with the --json comparison; give --json PATH too")
    try:
        result = compare([load_evaluation(spec) for spec in args.evaluations])
    except CompareError as e:
        raise SystemExit(f"prism compare: {e}") from None
    print(markdown(result))
    if args.json:
        write_json(args.json, {"evaluations": list(args.evaluations),
                               **({"note": args.note} if args.note is not None else {}), **result})
        print(f"wrote {args.json}")
    if args.plot:
        print(f"wrote {save_plot(result, args.plot)}")
    return 0
