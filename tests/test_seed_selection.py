"""Choosing a training seed on validation rollouts: the checks, the choice, and merged grids."""

from __future__ import annotations

import json

import pytest

from prism.grid_merge import merge_grids
from prism.seed_selection import check_selection, select_training_seeds, selection_markdown


def _cell(task, seed, test, val, reached=20, policy="prism"):
    return {"policy": policy, "task": task, "seed": seed, "success": test / 20, "successes": test, "trials": 20,
            "reached_decision": 20, "milestones": {},
            "validation": {"seeds": [1], "success": val / 20, "successes": val, "trials": 20,
                           "reached_decision": reached}}


def test_selection_refuses_test_seeds_and_a_single_training_seed():
    check_selection([], [0], [0])  # no selection asked: nothing to check
    check_selection([1, 2], [0], [0, 1])
    with pytest.raises(ValueError, match="shares evaluation seeds \\[1\\].*tunes on the test set"):
        check_selection([1, 2], [0, 1], [0, 1, 2])
    with pytest.raises(ValueError, match="give two or more"):
        check_selection([1], [0], [3])


def test_the_seed_best_on_validation_is_reported_on_test_beside_the_mean():
    cells = [_cell("RetrieveFruit", 0, test=11, val=8), _cell("RetrieveFruit", 1, test=8, val=12),
             _cell("RetrieveFruit", 2, test=12, val=12, reached=18),           # tie on success: fewer reached
             _cell("RetrieveOil", 0, test=7, val=5), _cell("RetrieveOil", 1, test=3, val=5),  # full tie: lower seed
             {**_cell("CookMeat", 0, test=1, val=1), "validation": None}]       # not evaluated for selection
    rows = {r["task"]: r for r in select_training_seeds(cells)}
    assert set(rows) == {"RetrieveFruit", "RetrieveOil"}
    fruit = rows["RetrieveFruit"]
    assert fruit["chosen_seed"] == 1 and fruit["test_success"] == 0.4 and fruit["seeds"] == 3
    assert fruit["validation_success_by_seed"] == {"0": 0.4, "1": 0.6, "2": 0.6}
    assert fruit["mean_test_success_over_seeds"] == pytest.approx((11 + 8 + 12) / 60, abs=1e-4)
    assert rows["RetrieveOil"]["chosen_seed"] == 0
    md = selection_markdown(list(rows.values()))
    assert "| RetrieveFruit | prism | 0: 0.40, 1: 0.60, 2: 0.60 | 1 | 0.40 (8/20) | 0.52 |" in md
    assert "| **mean** | | | | **0.38** | 0.38 |" in md  # (0.40 + 0.35) / 2 and (0.52 + 0.25) / 2
    # with a second policy each gets its own mean row
    base = [_cell("RetrieveFruit", 0, test=2, val=3, policy="prism-nomem"),
            _cell("RetrieveFruit", 1, test=4, val=1, policy="prism-nomem")]
    md = selection_markdown(select_training_seeds(cells + base))
    assert "| **mean** | prism | | | **0.38** | 0.38 |" in md and "| **mean** | prism-nomem | | | **0.10** | 0.15 |" in md


def test_merged_grids_are_selected_from_their_cells(tmp_path):
    paths = []
    for name, cells in (("a", [_cell("RetrieveFruit", 0, 11, 8)]), ("b", [_cell("RetrieveFruit", 1, 8, 12)])):
        grid = {"cells": cells, "tasks": ["RetrieveFruit"], "policies": ["prism"], "train_seeds": [cells[0]["seed"]],
                "eval_seeds": [0], "episodes": 50, "trials": 20, "variant": "lite", "recipe": "lite_switches.yaml",
                "overrides": [], "collect_perturb": 0.15, "encoder_id": "patch4", "temporal_ensemble": None,
                "select_on": [1]}
        path = tmp_path / name / "results.json"
        path.parent.mkdir()
        path.write_text(json.dumps(grid))
        paths.append(path)
    data = merge_grids(paths, tmp_path / "merged")
    assert data["select_on"] == [1] and data["selection"][0]["chosen_seed"] == 1
    assert "chosen on the validation seeds" in (tmp_path / "merged" / "table.md").read_text()
    # a grid that selected on other seeds is not merged with these
    other = json.loads(paths[1].read_text())
    other["select_on"] = [2]
    paths[1].write_text(json.dumps(other))
    with pytest.raises(ValueError, match="select_on"):
        merge_grids(paths, tmp_path / "merged2")
