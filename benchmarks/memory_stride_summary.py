"""Memory stride 4 against 8 at the same span of memory, paired by task (docs/results.md).

PRISM is called, and sees the scene, every ``memory_stride`` control steps; at stride 4 with 128
memory steps it remembers the same 25.6 s as at stride 8 with 64. Each task's demonstrations are
collected once and both strides train on them (``prism experiment grid ... --eval-seeds 1`` for
stride 4, the same with ``--data-from`` for stride 8; ``prism eval ... --seeds 0`` for the test
seed). This script reads every evaluation under the folders it is given, whichever command wrote it
(a grid's ``runs/*/eval/eval.json`` or a ``prism eval --json`` file), and sorts each by what its
checkpoint says about itself: the task, the memory stride (``policy/training_data.json``) and the
training seed (the run's ``config.yaml``). Evaluation seed 1 is validation, 0 is test. An ensemble
(``prism eval A B --ensemble mean``) is a row of its own, named by its members' training seeds ("0+1"),
kept out of the single-policy means.

    python benchmarks/memory_stride_summary.py outputs/stride4 outputs/stride8 outputs/stride4_test \\
        outputs/stride8_test --json benchmarks/results/memory_stride4.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from prism.evaluation.report import write_json  # noqa: E402
from prism.evaluation.runner import eval_seed_of  # noqa: E402

ROLES = {1: "validation", 0: "test"}
STRIDES = (8, 4)  # the baseline (lite_switches) first
KEPT = ("success", "successes", "trials", "reached_decision", "milestones")


def evaluation_files(folders: list[Path]) -> list[tuple[Path, dict]]:
    """Every JSON file under the folders that is an evaluation report (a checkpoint and its tasks), read."""
    found = []
    for folder in folders:
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no such folder")
        for f in sorted(folder.rglob("*.json")):
            if "checkpoints" in f.parts:  # a run's saved checkpoints hold config JSON, no evaluations
                continue
            try:
                data = json.loads(f.read_text())
            except ValueError as e:
                raise ValueError(f"{f} is not valid JSON ({e}); rerun the evaluation that wrote it") from e
            if isinstance(data, dict) and {"checkpoint", "tasks"} <= data.keys() and isinstance(data["tasks"], dict):
                found.append((f, data))
    return found


def evaluation_row(path: Path, data: dict) -> dict:
    """One evaluation: which policy (task, stride, training seed; for an ensemble, its members' seeds joined
    as "0+1"), on which evaluation seed, with what result."""
    members = [Path(p) for p in data.get("ensemble") or [data["checkpoint"]]]
    infos = [_policy_info(path, m) for m in members]
    strides = sorted({stride for stride, _ in infos})
    if len(strides) != 1:
        raise ValueError(f"{path} is an ensemble of policies at memory strides {strides}; pair ensembles of one stride")
    train_seed = infos[0][1] if len(members) == 1 else "+".join(str(seed) for _, seed in infos)
    if len(data["tasks"]) != 1:
        raise ValueError(f"{path} holds {len(data['tasks'])} tasks; evaluate one task per report")
    task, result = next(iter(data["tasks"].items()))
    seeds = sorted({eval_seed_of(s) for s in result["seeds"]})
    if len(seeds) != 1:
        raise ValueError(f"{path} pools evaluation seeds {seeds}; evaluate each seed on its own")
    return {"task": task, "memory_stride": strides[0], "training_seed": train_seed,
            "eval_seed": seeds[0], "role": ROLES.get(seeds[0], "other"),
            "checkpoint": ", ".join(_shown(m) for m in members), "report": _shown(path),
            **{k: result.get(k) for k in KEPT}}


def _policy_info(report: Path, policy: Path) -> tuple[int, int | None]:
    """(memory stride, training seed) of a policy folder, from its training_data.json and its run's config.yaml."""
    info_file = policy / "training_data.json"
    if not info_file.exists():
        raise FileNotFoundError(f"{report} evaluated {policy}, which has no training_data.json: run this script "
                                "where the runs are, or with the folders that hold them")
    stride = int(json.loads(info_file.read_text())["memory_stride"])
    config = policy.parent / "config.yaml"
    return stride, yaml.safe_load(config.read_text()).get("seed") if config.exists() else None


def _is_ensemble(cell: dict) -> bool:
    return isinstance(cell.get("training_seed"), str)


def _seed_key(cell: dict) -> str:
    return str(cell.get("training_seed") or 0)


def _shown(path: Path) -> str:
    """A path as the JSON keeps it: relative to where the script runs when it lies below, so the
    summary reads the same on every machine."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def summarize(folders: list[Path]) -> dict:
    rows = [evaluation_row(f, data) for f, data in evaluation_files(folders)]
    cells: dict[tuple, dict] = {}
    for r in rows:
        key = (r["task"], r["memory_stride"], r["training_seed"])
        cell = cells.setdefault(key, {"task": r["task"], "memory_stride": r["memory_stride"],
                                      "training_seed": r["training_seed"], "checkpoint": r["checkpoint"]})
        if r["role"] in cell:
            raise ValueError(f"two {r['role']} evaluations of {r['checkpoint']}: {cell[r['role']]['report']} and "
                             f"{r['report']}; keep one")
        cell[r["role"]] = {k: r[k] for k in (*KEPT, "eval_seed", "report")}
    order = {s: i for i, s in enumerate(STRIDES)}
    ordered = sorted(cells.values(), key=lambda c: (c["task"], _is_ensemble(c), _seed_key(c),
                                                    order.get(c["memory_stride"], len(order))))
    choice = chosen_on_validation(ordered)
    return {"what": __doc__.split("\n\n")[0], "folders": [str(f) for f in folders], "cells": ordered,
            "paired_means": paired_means(ordered), "chosen_on_validation": choice,
            "markdown": markdown(ordered) + ("\n" + choice_markdown(choice) if choice["tasks"] else "")}


def chosen_on_validation(cells: list[dict]) -> dict:
    """Per task (and training seed), the stride with the higher validation success (a tie keeps stride 8,
    the recipe's and the cheaper), reported on test; over the single-policy rows with both strides on both seeds."""
    single = [c for c in cells if not _is_ensemble(c)]
    val, test = _pairs(single, "validation"), _pairs(single, "test")
    rows = []
    for task in sorted(set(val) & set(test)):
        stride = 4 if val[task][4] > val[task][8] else 8
        rows.append({"task": task, "stride": stride, "validation": val[task][stride], "test": test[task][stride],
                     "test_stride_8": test[task][8]})
    n = len(rows)
    return {"tasks": rows, "test_mean": round(sum(r["test"] for r in rows) / n, 4) if n else None,
            "test_mean_stride_8": round(sum(r["test_stride_8"] for r in rows) / n, 4) if n else None}


def choice_markdown(choice: dict) -> str:
    lines = ["| task | stride chosen on validation | its validation | its test | stride 8, test |",
             "|---|---|---|---|---|"]
    for r in choice["tasks"]:
        lines.append(f"| {r['task']} | {r['stride']} | {r['validation']:.2f} | {r['test']:.2f} | "
                     f"{r['test_stride_8']:.2f} |")
    lines.append(f"| **mean** | | | **{choice['test_mean']:.2f}** | {choice['test_mean_stride_8']:.2f} |")
    return "\n".join(lines) + "\n"


def row_label(cell: dict) -> str:
    """A table row: the task, and the training seed(s) where not seed 0 alone (strides pair within a seed)."""
    seed = _seed_key(cell)
    return cell["task"] if seed == "0" else f"{cell['task']}, {group_label(seed)}"


def group_label(seed: str) -> str:
    """"training seed 1", or for an ensemble's joined seeds "training seeds 0+1 as one"."""
    return f"training seeds {seed} as one" if "+" in seed else f"training seed {seed}"


def _pairs(cells: list[dict], role: str) -> dict[str, dict[int, float]]:
    """row -> stride -> success on ``role``, for rows with that role measured at both strides."""
    by_task: dict[str, dict[int, float]] = {}
    for c in cells:
        if role in c and c["memory_stride"] in STRIDES:
            by_task.setdefault(row_label(c), {})[c["memory_stride"]] = c[role]["success"]
    return {t: s for t, s in by_task.items() if set(s) == set(STRIDES)}


def paired_means(cells: list[dict]) -> dict:
    """Per role, the mean success of each stride over the single-policy rows measured at both; where paired
    rows come from more than one training seed (or ensemble), also per seed (one row per task each, so no
    task counts twice)."""
    out = {}
    single = [c for c in cells if not _is_ensemble(c)]
    groups = list(dict.fromkeys(_seed_key(c) for c in sorted(cells, key=lambda c: (_is_ensemble(c), _seed_key(c)))))
    for role in ROLES.values():
        pairs = _pairs(single, role)
        per_seed = {}
        for seed in groups:
            seed_pairs = _pairs([c for c in cells if _seed_key(c) == seed], role)
            if seed_pairs:
                per_seed[seed] = {"tasks": sorted(seed_pairs), **_means(seed_pairs)}
        if pairs:
            out[role] = {"tasks": sorted(pairs), **_means(pairs)}
        if len(per_seed) > 1 or (per_seed and not pairs):
            out.setdefault(role, {})["by_training_seed"] = per_seed
    return out


def _means(pairs: dict[str, dict[int, float]]) -> dict[str, float]:
    return {f"stride {s}": round(sum(p[s] for p in pairs.values()) / len(pairs), 4) for s in STRIDES}


def _fmt(cell: dict | None, role: str) -> str:
    if cell is None or role not in cell:
        return "not run"
    r = cell[role]
    return f"{r['success']:.2f} ({r['successes']}/{r['trials']})"


def markdown(cells: list[dict]) -> str:
    lines = ["| task | stride 8, validation (seed 1) | stride 4, validation | stride 8, test (seed 0) | "
             "stride 4, test |", "|---|---|---|---|---|"]
    for label in dict.fromkeys(row_label(c) for c in cells):
        by_stride = {c["memory_stride"]: c for c in cells if row_label(c) == label}
        lines.append(f"| {label} | " + " | ".join(_fmt(by_stride.get(s), role) for role in ROLES.values()
                                                 for s in STRIDES) + " |")
    means = paired_means(cells)
    row = []
    for role in ROLES.values():
        for s in STRIDES:
            m = means.get(role, {})
            row.append(f"**{m[f'stride {s}']:.2f}** ({len(m['tasks'])} rows)" if "tasks" in m else "")
    lines.append("| **mean over the single-policy rows run at both strides** | " + " | ".join(row) + " |")
    groups = dict.fromkeys(seed for m in means.values() for seed in m.get("by_training_seed", {}))
    for seed in groups:
        row = []
        for role in ROLES.values():
            m = means.get(role, {}).get("by_training_seed", {}).get(seed)
            row += [f"{m[f'stride {s}']:.2f} ({len(m['tasks'])} rows)" if m else "" for s in STRIDES]
        lines.append(f"| mean over {group_label(seed)}'s rows | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", type=Path, nargs="+", help="folders holding the evaluations (searched recursively)")
    p.add_argument("--json", type=Path, required=True, help="where to write the summary")
    p.add_argument("--note", action="append", default=[], metavar="KEY=TEXT",
                   help="a line about the runs to keep in the JSON, e.g. machine='2-core Intel Xeon'; repeatable")
    args = p.parse_args(argv)
    notes = {}
    for n in args.note:
        key, sep, text = n.partition("=")
        if not sep or not key:
            p.error(f"--note {n!r}: write KEY=TEXT")
        notes[key] = text
    data = summarize(args.folders)
    write_json(args.json, {**notes, **data})
    print(data["markdown"])
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
