"""Choosing a training seed on validation rollouts, and reporting it on separate test seeds.

The training seed moves a lite-task cell by up to 0.6 of success (README), and neither the
training nor a held-out loss tells the seeds apart. ``prism experiment grid --seeds 0 1 2
--eval-seeds 0 --select-on 1`` evaluates every run on the validation seeds (``--select-on``)
as well, keeps per task and policy the seed that did best there, and reports that seed's success
on the test seeds (``--eval-seeds``) next to the mean over all seeds. The two seed sets must be
disjoint: choosing on the seeds you report would tune on the test set.

Each cell of such a grid carries ``validation`` ({success, successes, trials, reached_decision,
seeds}); :func:`select_training_seeds` needs nothing else, so merged grids are selected the same way.
"""

from __future__ import annotations


def check_selection(select_on: list[int] | tuple[int, ...], eval_seeds, train_seeds) -> None:
    """Refuse, before any work, a selection that tunes on the test seeds or has nothing to choose."""
    if not select_on:
        return
    shared = sorted(set(select_on) & set(eval_seeds))
    if shared:
        raise ValueError(f"--select-on {list(select_on)} shares evaluation seeds {shared} with --eval-seeds "
                         f"{list(eval_seeds)}: choosing a training seed on the seeds you report tunes on the test "
                         "set; pick validation seeds that are not evaluation seeds")
    if len(set(train_seeds)) < 2:
        raise ValueError(f"--select-on chooses one of several training seeds, but --seeds is {list(train_seeds)}: "
                         "give two or more")


def validation_rank(cell: dict) -> tuple:
    """Best first: validation success, then trials that reached the decision, then the lower seed."""
    v = cell["validation"]
    return (-v["success"], -(v.get("reached_decision") or 0), cell["seed"])


def rows_by_policy(rows: list[dict]) -> list[tuple[str, list[dict]]]:
    """(label, that policy's rows) per policy, in order, for one mean row each: a memory policy and its
    baseline are never averaged together; the label names the policy only when there are several."""
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    return [(f" {p} " if len(policies) > 1 else " ", [r for r in rows if r["policy"] == p]) for p in policies]


def select_training_seeds(cells: list[dict]) -> list[dict]:
    """Per (task, policy) with validation results: every seed's validation success, the chosen
    seed, its test success and the mean test success over the seeds."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for c in cells:
        if c.get("validation") is not None:
            groups.setdefault((c["task"], c["policy"]), []).append(c)
    rows = []
    for (task, policy), mine in groups.items():
        chosen = min(mine, key=validation_rank)
        rows.append({
            "task": task, "policy": policy, "validation_seeds": chosen["validation"]["seeds"],
            "validation_success_by_seed": {str(c["seed"]): c["validation"]["success"] for c in mine},
            "chosen_seed": chosen["seed"], "test_success": chosen["success"],
            "test_successes": chosen["successes"], "test_trials": chosen["trials"],
            "mean_test_success_over_seeds": round(sum(c["success"] for c in mine) / len(mine), 4),
            "seeds": len(mine)})
    return rows


def selection_markdown(rows: list[dict]) -> str:
    if not rows:
        return ""
    lines = ["| task | policy | validation success by training seed | chosen seed | its test success | "
             "mean test success over seeds |", "|---|---|---|---|---|---|"]
    for r in rows:
        by_seed = ", ".join(f"{s}: {v:.2f}" for s, v in r["validation_success_by_seed"].items())
        lines.append(f"| {r['task']} | {r['policy']} | {by_seed} | {r['chosen_seed']} | {r['test_success']:.2f} "
                     f"({r['test_successes']}/{r['test_trials']}) | {r['mean_test_success_over_seeds']:.2f} |")
    for label, mine in rows_by_policy(rows):
        n = len(mine)
        lines.append(f"| **mean** |{label}| | | **{sum(r['test_success'] for r in mine) / n:.2f}** | "
                     f"{sum(r['mean_test_success_over_seeds'] for r in mine) / n:.2f} |")
    return "\n".join(lines) + "\n"
