"""benchmarks/feature_sharpness_summary.py: one grid evaluated on two seeds, split back per seed and
set beside the committed patch4 cells."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from _benchmark_helpers import load_benchmark

ROOT = Path(__file__).parents[1]


def _script():
    return load_benchmark("feature_sharpness_summary")


def _trial(eval_seed: int, i: int, success: bool) -> dict:
    return {"seed": 1_000_000 + 10_000 * eval_seed + i, "success": success, "steps": 10,
            "milestones": {"first": True, "second": success}}


def _fake_grid(tmp_path: Path, tasks: dict[str, tuple[int, int]], encoder: str = "patch4x8", seed: int = 0) -> Path:
    """tasks: name -> (successes on validation seed 1, successes on test seed 0), of 4 trials each."""
    cells = []
    for task, (val, test) in tasks.items():
        trials = [_trial(1, i, i < val) for i in range(4)] + [_trial(0, i, i < test) for i in range(4)]
        run = tmp_path / "runs" / f"{task}-lite-prism-seed{seed}" / "eval"
        run.mkdir(parents=True)
        (run / "eval.json").write_text(json.dumps({"tasks": {task: {"per_trial": trials}}}))
        cells.append({"policy": "prism", "task": task, "seed": seed, "successes": val + test, "trials": 8})
    (tmp_path / "results.json").write_text(json.dumps({"encoder_id": encoder, "cells": cells}))
    return tmp_path


def _committed():
    results = ROOT / "benchmarks" / "results"
    return (json.loads((results / "seed_selection_validation.json").read_text()),
            json.loads((results / "seed_ensembles_validation.json").read_text()))


def test_trials_are_split_back_into_their_evaluation_seeds(tmp_path):
    m = _script()
    assert [m.eval_seed_of(s) for s in (1_000_000, 1_000_019, 1_010_000, 1_010_019)] == [0, 0, 1, 1]
    grid = _fake_grid(tmp_path / "seed0", {"RetrieveFruit": (3, 1), "RelocateBowls": (0, 2)})
    seed2 = _fake_grid(tmp_path / "seed2", {"RelocateBowls": (4, 0)}, seed=2)
    summary = m.summarise([grid, seed2], *_committed())
    fruit, bowls = summary["rows"]
    assert fruit["task"] == "RetrieveFruit" and bowls["task"] == "RelocateBowls"  # the README's task order
    assert fruit["patch4x8"]["validation"] == {"successes": 3, "trials": 4, "success": 0.75,
                                               "milestones": {"first": 4, "second": 3}}
    assert fruit["patch4x8"]["test"]["successes"] == 1 and bowls["patch4x8"]["test"]["success"] == 0.5
    # the committed patch4 cells: RetrieveFruit seed 0 scored 0.65 on test and 0.55 on validation
    assert (fruit["base0_test"], fruit["base0_val"]) == (0.65, 0.55)
    assert summary["average"]["sharp_test"] == pytest.approx((0.25 + 0.5) / 2)
    assert len(summary["tasks_missing"]) == 6 and "CookMeat" in summary["tasks_missing"]
    assert "| **average over 2 tasks** | **0.38** |" in summary["markdown"]
    # a second grid's seed stays out of the seed-0 table and is listed beside patch4's three seeds
    assert summary["more_training_seeds"]["RelocateBowls"]["2"]["validation"]["successes"] == 4
    seeds = summary["markdown_seeds"].splitlines()
    assert seeds[2:4] == ["| RelocateBowls | patch4x8 | 0 | 0.50 (2/4) | 0.00 (0/4) |",
                          "| RelocateBowls | patch4x8 | 2 | 0.00 (0/4) | 1.00 (4/4) |"]
    assert len(seeds) == 2 + 2 + 3 and "RetrieveFruit" not in summary["markdown_seeds"]


def test_a_grid_of_other_features_or_one_seed_is_refused(tmp_path):
    m = _script()
    with pytest.raises(SystemExit, match="patch4"):
        m.summarise([_fake_grid(tmp_path / "a", {"RetrieveFruit": (1, 1)}, encoder="patch4")], *_committed())
    grid = _fake_grid(tmp_path / "b", {"RetrieveFruit": (1, 1)})
    path = grid / "runs" / "RetrieveFruit-lite-prism-seed0" / "eval" / "eval.json"
    only_test = json.loads(path.read_text())
    only_test["tasks"]["RetrieveFruit"]["per_trial"] = only_test["tasks"]["RetrieveFruit"]["per_trial"][4:]
    path.write_text(json.dumps(only_test))
    with pytest.raises(SystemExit, match="expected 1 and 0"):
        m.summarise([grid], *_committed())
    with pytest.raises(SystemExit, match="two patch4x8 runs"):
        m.summarise([_fake_grid(tmp_path / "c", {"CookMeat": (1, 1)})] * 2, *_committed())
