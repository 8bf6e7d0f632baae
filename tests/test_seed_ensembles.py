"""Ensembles of training seeds in a grid: the checks, the table, and merged grids."""

from __future__ import annotations

import json

import pytest

from prism.grid_merge import merge_grids
from prism.seed_ensembles import check_ensemble_choice, ensemble_groups, ensemble_markdown, ensemble_row


def _cell(task, seed, test, val=None, policy="prism"):
    cell = {"policy": policy, "task": task, "seed": seed, "success": test / 20, "successes": test, "trials": 20,
            "reached_decision": 20, "milestones": {}, "checkpoint": f"runs/{task}-{policy}-seed{seed}/policy"}
    if val is not None:
        cell["validation"] = {"seeds": [1], "success": val / 20, "successes": val, "trials": 20, "reached_decision": 20}
    return cell


def _result(k, seeds=(0,)):
    return {"success": k / 20, "successes": k, "trials": 20, "reached_decision": 19, "milestones": {"x": k},
            "seeds": list(seeds)}


def test_ensemble_choice_is_checked_before_any_work():
    check_ensemble_choice(None, [0])  # not asked: nothing to check
    check_ensemble_choice("median", [0, 1])
    with pytest.raises(ValueError, match="give two or more"):
        check_ensemble_choice("mean", [3, 3])
    with pytest.raises(ValueError, match="must be one of"):
        check_ensemble_choice("max", [0, 1])


def test_groups_need_two_seeds_and_rows_sit_beside_their_members():
    cells = [_cell("RetrieveFruit", 2, 10, 12), _cell("RetrieveFruit", 0, 13, 11), _cell("RetrieveFruit", 1, 5, 8),
             _cell("CookMeat", 0, 7)]  # one seed: no ensemble
    groups = ensemble_groups(cells)
    assert list(groups) == [("RetrieveFruit", "prism")]
    mine = groups[("RetrieveFruit", "prism")]
    assert [c["seed"] for c in mine] == [0, 1, 2]
    row = ensemble_row("RetrieveFruit", "prism", mine, "mean", _result(16), _result(15, seeds=[1]) | {"seeds": [1]})
    assert row["seeds"] == [0, 1, 2] and row["checkpoints"][1] == "runs/RetrieveFruit-prism-seed1/policy"
    assert row["success"] == 0.8 and row["milestones"] == {"x": 16}
    assert row["mean_member_success"] == pytest.approx(28 / 60, abs=1e-4) and row["best_member_success"] == 0.65
    assert row["validation"] == {"seeds": [1], "success": 0.75, "successes": 15, "trials": 20, "reached_decision": 19,
                                 "mean_member_success": pytest.approx(31 / 60, abs=1e-4)}
    # the seed --select-on would choose: the best validation success (seed 2: 12 of 20)
    assert row["chosen_member"] == {"seed": 2, "success": 0.5, "successes": 10, "trials": 20}
    md = ensemble_markdown([row])
    assert "| RetrieveFruit | prism | 0, 1, 2 | 0.80 (16/20) | 0.50 (seed 2) | 0.47 | 0.65 | 0.75 (15/20) | 0.52 |" in md
    assert "| **mean** | | | **0.80** | 0.50 | 0.47 | 0.65 | 0.75 | 0.52 |" in md
    # a row recorded before the chosen member was: a dash, and no mean over a partial column
    old = {k: v for k, v in row.items() if k != "chosen_member"}
    md = ensemble_markdown([row, old | {"task": "RetrieveOil"}])
    assert "| RetrieveOil | prism | 0, 1, 2 | 0.80 (16/20) | – | 0.47 |" in md and "| **mean** | | | **0.80** | – |" in md
    plain = ensemble_markdown([ensemble_row("RetrieveFruit", "prism", mine, "median", _result(12))])
    assert "validation" not in plain and "| RetrieveFruit | prism | 0, 1, 2 | 0.60 (12/20) | 0.47 | 0.65 |" in plain
    # a second policy gets its own mean row, not one average over both
    base = [_cell("RetrieveFruit", s, k, policy="prism-nomem") for s, k in ((0, 2), (1, 1))]
    both = ensemble_markdown([ensemble_row("RetrieveFruit", "prism", mine, "mean", _result(16)),
                              ensemble_row("RetrieveFruit", "prism-nomem", base, "mean", _result(3))])
    assert "| **mean** | prism | | **0.80** |" in both and "| **mean** | prism-nomem | | **0.15** | 0.07 | 0.10 |" in both


def _grid(tmp_path, name, cells, ensembles, ensemble="mean"):
    grid = {"cells": cells, "tasks": sorted({c["task"] for c in cells}), "policies": ["prism"],
            "train_seeds": sorted({c["seed"] for c in cells}), "eval_seeds": [0], "episodes": 50, "trials": 20,
            "variant": "lite", "recipe": "lite_switches.yaml", "overrides": [], "collect_perturb": 0.15,
            "encoder_id": "patch4", "temporal_ensemble": None, "ensemble": ensemble, "ensembles": ensembles}
    path = tmp_path / name / "results.json"
    path.parent.mkdir()
    path.write_text(json.dumps(grid))
    return path


def test_merged_grids_carry_their_ensembles_and_refuse_a_second_of_the_same_pair(tmp_path):
    fruit = [_cell("RetrieveFruit", 0, 13), _cell("RetrieveFruit", 1, 5)]
    oil = [_cell("RetrieveOil", 0, 7), _cell("RetrieveOil", 1, 3)]
    a = _grid(tmp_path, "a", fruit, [ensemble_row("RetrieveFruit", "prism", fruit, "mean", _result(16))])
    b = _grid(tmp_path, "b", oil, [ensemble_row("RetrieveOil", "prism", oil, "mean", _result(8))])
    data = merge_grids([a, b], tmp_path / "merged")
    assert [(r["task"], r["successes"], r["source"]) for r in data["ensembles"]] == \
        [("RetrieveFruit", 16, str(a)), ("RetrieveOil", 8, str(b))]
    assert "| **mean** | | | **0.60** |" in (tmp_path / "merged" / "table.md").read_text()
    # two ensembles of the same task and policy would be two answers to one question
    c = _grid(tmp_path, "c", [_cell("RetrieveFruit", 2, 9), _cell("RetrieveFruit", 3, 9)],
              [ensemble_row("RetrieveFruit", "prism", fruit, "mean", _result(12))])
    with pytest.raises(ValueError, match="ensemble of prism on RetrieveFruit is in both"):
        merge_grids([a, c], tmp_path / "merged2")
    # ensembles change no cell: a grid from before the option merges, and a median row says it is one
    cook = [_cell("CookMeat", 0, 7), _cell("CookMeat", 1, 7)]
    d = _grid(tmp_path, "d", cook, [ensemble_row("CookMeat", "prism", cook, "median", _result(6))], ensemble="median")
    e = _grid(tmp_path, "e", [_cell("RelocateBowls", 0, 0)], [])
    old = json.loads(e.read_text())
    del old["ensemble"], old["ensembles"]
    e.write_text(json.dumps(old))
    data = merge_grids([a, d, e], tmp_path / "merged3")
    assert len(data["cells"]) == 5 and [r["reduce"] for r in data["ensembles"]] == ["mean", "median"]
    assert "| CookMeat | prism | 0, 1 (median) | 0.30 (6/20) |" in (tmp_path / "merged3" / "table.md").read_text()


def _load_summary_script():
    from _benchmark_helpers import load_benchmark

    return load_benchmark("seed_ensembles_summary")


def _eval_json(path, task, k, milestones=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    trials = [{"seed": 0, "success": i < k, "steps": 10} for i in range(20)]
    path.write_text(json.dumps({"tasks": {task: _result(k) | {"per_trial": trials, "gate_trace": [0.5],
                                                             "milestones": milestones or {}}}}))


def test_the_summary_script_reads_the_reproduce_commands_outputs(tmp_path):
    """benchmarks/seed_ensembles_summary.py: the ensembles evaluated one by one (mean and median on
    both seed sets) and the grids' rows, in one table; the reduction is chosen on validation only."""
    summary = _load_summary_script()
    out = tmp_path / "outputs"
    cells = []
    for task, tests, vals in (("RetrieveFruit", (13, 5, 10), (11, 8, 12)), ("RetrieveOil", (7, 3, 5), (9, 2, 2)),
                              ("MicrowaveBreadsticks", (6, 4, 8), (5, 6, 9))):
        cells += [_cell(task, s, t, v) for s, (t, v) in enumerate(zip(tests, vals))]
        for reduce, test, val in (("mean", 15, 16), ("median", 18, 10)):  # the median wins on test only
            _eval_json(out / "ens" / f"{task}-{reduce}-seed0.json", task, test)
            _eval_json(out / "ens" / f"{task}-{reduce}-seed1.json", task, val)
    selection = tmp_path / "selection.json"
    selection.write_text(json.dumps({"cells": cells}))
    with pytest.raises(SystemExit, match="cook/results.json is missing"):
        summary.main(["--outputs", str(out), "--selection", str(selection)])
    for name, task, policy in (("cook", "CookMeat", "prism"), ("bowls", "RelocateBowls", "prism"),
                               ("rest3", "WashAndReturnToContainer", "prism"),
                               ("nomem", "RetrieveFruit", "prism-nomem"), ("nomem_oil", "RetrieveOil", "prism-nomem"),
                               ("nomem3", "WashAndReturnToContainer", "prism-nomem"),
                               ("nomem_wros", "WashAndReturnToOriginalSpot", "prism-nomem"),
                               ("nomem_cook", "CookMeat", "prism-nomem")):
        mine = [_cell(task, s, 4 + s, 6, policy=policy) for s in range(3)]
        row = ensemble_row(task, policy, mine, "mean", _result(9), _result(7, seeds=[1]) | {"seeds": [1]})
        _grid(tmp_path / "outputs", name, mine, [row]).write_text(json.dumps(
            json.loads((out / name / "results.json").read_text()) | {"select_on": [1], "markdown": ""}))
    assert summary.main(["--outputs", str(out), "--selection", str(selection), "--json", str(tmp_path / "s.json"),
                         "--machine", "test"]) == 0
    data = json.loads((tmp_path / "s.json").read_text())
    assert data["reduction_choice"]["chosen"] == "mean"  # 16 of 20 on validation against 10
    assert data["tasks_with_prism_ensembles"] == ["RetrieveFruit", "RetrieveOil", "MicrowaveBreadsticks", "CookMeat",
                                                  "RelocateBowls", "WashAndReturnToContainer"]
    md = data["markdown"]["prism"]
    # RetrieveFruit: seed 2 has the best validation (12), its test is 10 of 20
    assert "| RetrieveFruit | prism | 0, 1, 2 | 0.75 (15/20) | 0.50 (seed 2) | 0.47 | 0.65 | 0.80 (16/20) |" in md
    assert "prism-nomem" not in md and "| RetrieveFruit | prism-nomem |" in data["markdown"]["memoryless"]
    assert data["ensembles"][0]["checkpoints"][1] == "outputs/seeds/runs/RetrieveFruit-lite-prism-seed1/policy"
    assert data["sanity_check"] is None  # the self-ensemble was not run here
    # memory's margin: every task with both ensembles, PRISM's chosen reduction (mean: 15/20 on test)
    margin = data["markdown"]["memory_margin"].splitlines()
    assert [line.split(" | ")[0] for line in margin[2:]] == [
        "| RetrieveFruit", "| RetrieveOil", "| CookMeat", "| WashAndReturnToContainer", "| **mean over 4 tasks**"]
    assert "| RetrieveFruit | 0.75 (15/20) | 0.45 (9/20) | **+0.30** | 0.47 | 0.25 | +0.22 |" in margin
