"""Ensembles of training seeds: a grid's runs of one task and policy acting as one policy.

``prism experiment grid --seeds 0 1 2 --ensemble mean`` evaluates, per task and policy, the
policies of every training seed together (``prism eval A B C --ensemble mean``: each streams its
own memory, their chunks are combined at every call) on the grid's evaluation seeds, and on its
``--select-on`` validation seeds where given, and reports it beside the mean and the best single
seed. ``prism experiment scaling --seeds 0 1 2 --ensemble mean`` does the same per memory budget n.
It costs no training, only evaluation (each call runs every member).

Each row of ``ensembles`` in a grid's results.json is self-contained (its members, its reduction),
so ``prism experiment merge`` carries the rows over; they change no cell, so grids with and without
ensembles merge.
"""

from __future__ import annotations

from pathlib import Path

from .evaluation.agents import ENSEMBLE_REDUCTIONS
from .seed_selection import rows_by_policy, validation_rank


def check_ensemble_choice(ensemble: str | None, train_seeds) -> None:
    """Refuse, before any work, an ensemble that is unknown or would have one member."""
    if ensemble is None:
        return
    if ensemble not in ENSEMBLE_REDUCTIONS:
        raise ValueError(f"--ensemble must be one of {list(ENSEMBLE_REDUCTIONS)}, got {ensemble!r}")
    if len(set(train_seeds)) < 2:
        raise ValueError(f"--ensemble combines the policies of several training seeds, but --seeds is "
                         f"{list(train_seeds)}: give two or more")


def ensemble_groups(cells: list[dict], by: tuple[str, ...] = ("task", "policy")) -> dict[tuple, list[dict]]:
    """(task, policy[, n ...]) -> its cells ordered by training seed, for every group with two or more
    seeds. A memory-scaling study groups by memory budget too: ``by=("task", "policy", "n")``."""
    groups: dict[tuple, list[dict]] = {}
    for c in cells:
        groups.setdefault(tuple(c[k] for k in by), []).append(c)
    return {k: sorted(v, key=lambda c: c["seed"]) for k, v in groups.items() if len(v) >= 2}


def ensemble_folder(out: Path, task: str, variant: str, policy: str, seeds: list[int], reduce: str,
                    validation: bool = False, execution: str = "") -> Path:
    """Where one ensemble's evaluation lives; ``execution`` tags other evaluated checkpoints or
    execution settings (e.g. ``-bestval``), so one setting never overwrites another."""
    name = f"{task}-{variant}-{policy}-seeds{'-'.join(map(str, seeds))}-{reduce}{execution}"
    return Path(out) / "ensembles" / (f"{name}-select" if validation else name)


def _summary(result: dict) -> dict:
    return {"success": result["success"], "successes": result["successes"], "trials": result["trials"],
            "reached_decision": result.get("reached_decision")}


def ensemble_row(task: str, policy: str, cells: list[dict], reduce: str, result: dict,
                 validation: dict | None = None) -> dict:
    """One ensemble's test result beside its members' mean and best test success and, when every
    member has validation results, the test success of the member ``--select-on`` would choose
    (the fair alternative: one training's cost at deployment, chosen without the test seeds)."""
    row = {"task": task, "policy": policy, "reduce": reduce, "seeds": [c["seed"] for c in cells],
           "checkpoints": [c["checkpoint"] for c in cells], **_summary(result),
           "milestones": result.get("milestones", {}),
           "mean_member_success": round(sum(c["success"] for c in cells) / len(cells), 4),
           "best_member_success": max(c["success"] for c in cells)}
    validated = all(c.get("validation") for c in cells)
    if validation is not None:
        row["validation"] = {"seeds": validation["seeds"], **_summary(validation)}
        if validated:
            row["validation"]["mean_member_success"] = round(
                sum(c["validation"]["success"] for c in cells) / len(cells), 4)
    if validated:
        chosen = min(cells, key=validation_rank)
        row["chosen_member"] = {"seed": chosen["seed"], "success": chosen["success"],
                                "successes": chosen["successes"], "trials": chosen["trials"]}
    return row


def _chosen(row: dict) -> str:
    c = row.get("chosen_member")  # absent in rows written before it was recorded
    return f"{c['success']:.2f} (seed {c['seed']})" if c else "–"


def ensemble_markdown(rows: list[dict]) -> str:
    if not rows:
        return ""
    val = all("validation" in r for r in rows)
    mixed = len({r["reduce"] for r in rows}) > 1  # merged grids may combine their seeds differently
    head = "| task | policy | training seeds | ensemble, test |"
    head += " seed chosen on validation, test |" if val else ""
    head += " mean seed, test | best seed, test (picked on test) |"
    head += " ensemble, validation | mean seed, validation |" if val else ""
    lines = [head, "|---" * (9 if val else 6) + "|"]
    for r in rows:
        seeds = ", ".join(map(str, r["seeds"])) + (f" ({r['reduce']})" if mixed else "")
        line = f"| {r['task']} | {r['policy']} | {seeds} | {r['success']:.2f} ({r['successes']}/{r['trials']}) |"
        line += f" {_chosen(r)} |" if val else ""
        line += f" {r['mean_member_success']:.2f} | {r['best_member_success']:.2f} |"
        if val:
            v = r["validation"]
            mean = v.get("mean_member_success")
            line += f" {v['success']:.2f} ({v['successes']}/{v['trials']}) | " + \
                    (f"{mean:.2f} |" if mean is not None else "– |")
        lines.append(line)
    for label, mine in rows_by_policy(rows):
        n = len(mine)
        tail = f"| **mean** |{label}| | **{sum(r['success'] for r in mine) / n:.2f}** |"
        if val:
            chosen = [r["chosen_member"]["success"] for r in mine if r.get("chosen_member")]
            tail += f" {sum(chosen) / n:.2f} |" if len(chosen) == n else " – |"
        tail += (f" {sum(r['mean_member_success'] for r in mine) / n:.2f} |"
                 f" {sum(r['best_member_success'] for r in mine) / n:.2f} |")
        if val:
            means = [r["validation"].get("mean_member_success") for r in mine]
            tail += f" {sum(r['validation']['success'] for r in mine) / n:.2f} | " + \
                    (f"{sum(means) / n:.2f} |" if None not in means else "– |")
        lines.append(tail)
    return "\n".join(lines) + "\n"
