"""benchmarks/paired_lever.py: a recipe change against the recipe, split by evaluation seed, paired by trial."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from _benchmark_helpers import load_benchmark
from prism.evaluation.runner import RolloutConfig


def _report(path: Path, task: str, eval_seeds: tuple[int, ...], wins: dict[int, list[int]], memory_errors=(),
            checkpoint: str | None = None) -> None:
    """An evaluation of ``task`` on ``eval_seeds`` (10 trials each); ``wins[s]``: which trials succeed."""
    per_trial = []
    for s in eval_seeds:
        for i, seed in enumerate(RolloutConfig(task=task, trials=10, seeds=(s,)).trial_seeds()):
            ok = i in wins.get(s, [])
            per_trial.append({"seed": seed, "success": ok, "error": None, "reached_decision": True,
                              "memory_error": (not ok) and i in memory_errors})
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"tasks": {task: {"per_trial": per_trial}},
                                **({"checkpoint": checkpoint} if checkpoint else {})}))


def test_a_grid_on_two_seeds_lines_up_with_one_report_per_seed(tmp_path):
    script = load_benchmark("paired_lever")
    for task in ("A", "B"):
        # the recipe: evaluation seed 0 in the grid's eval.json, seed 1 in a separate report
        _report(tmp_path / "base" / task / "eval.json", task, (0,), {0: [0, 1, 2, 3, 4, 5]})
        _report(tmp_path / "base" / f"{task}-seed1.json", task, (1,), {1: [0, 1]})
        # the change, one evaluation of both seeds; on A it loses trials 3-5 of seed 0 and wins 2-9 of seed 1
        wins = {0: [0, 1, 2], 1: list(range(10))} if task == "A" else {0: [0, 1, 2, 3, 4, 5], 1: [0, 1]}
        _report(tmp_path / "new" / task / "eval.json", task, (1, 0), wins, memory_errors=(3, 4))
    out = tmp_path / "res" / "lever.json"
    rc = script.main(["--tasks", "A", "B", "--base", str(tmp_path / "base/{task}/eval.json"),
                      str(tmp_path / "base/{task}-seed1.json"), "--new", str(tmp_path / "new/{task}/eval.json"),
                      "--seed-names", "1=validation", "0=test", "--json", str(out)])
    assert rc == 0 and out.with_suffix(".png").stat().st_size > 0
    res = json.loads(out.read_text())["evaluations"]
    assert set(res) == {"seed0", "seed1", "pooled"}
    a0, a1, ap = res["seed0"]["A"], res["seed1"]["A"], res["pooled"]["A"]
    assert (a0["new"]["successes"], a0["base"]["successes"], a0["new"]["trials"]) == (3, 6, 10)
    assert a0["new"]["memory_failures"] == 2                    # trials 3 and 4 failed with a memory error
    assert (a0["paired"]["only_new"], a0["paired"]["only_base"]) == (0, 3)
    assert (a1["paired"]["only_new"], a1["paired"]["only_base"]) == (8, 0)
    assert a1["paired"]["p_value"] == pytest.approx(2 * 0.5 ** 8)
    assert (ap["paired"]["paired_trials"], ap["new"]["successes"], ap["base"]["successes"]) == (20, 13, 8)
    assert res["seed1"]["B"]["paired"]["p_value"] == 1.0
    assert res["seed0"]["mean"] == pytest.approx({"new": (0.3 + 0.6) / 2, "base": 0.6})


def test_a_missing_file_or_task_is_named(tmp_path):
    script = load_benchmark("paired_lever")
    _report(tmp_path / "A.json", "A", (0,), {})
    with pytest.raises(SystemExit, match=r"B\.json not found"):
        script.main(["--tasks", "B", "--base", str(tmp_path / "{task}.json"), "--new", str(tmp_path / "A.json"),
                     "--json", str(tmp_path / "o.json")])
    with pytest.raises(SystemExit, match=r"has no evaluation of B"):
        script.main(["--tasks", "B", "--base", str(tmp_path / "A.json"), "--new", str(tmp_path / "A.json"),
                     "--json", str(tmp_path / "o.json")])


def test_two_policies_on_the_same_trial_seeds_are_refused(tmp_path):
    """Reports of one policy may overlap (counted once); two training seeds' reports cannot be pooled."""
    script = load_benchmark("paired_lever")
    _report(tmp_path / "seed0.json", "A", (0,), {0: [0]}, checkpoint="runs/A-seed0/policy")
    _report(tmp_path / "seed0_again.json", "A", (0, 1), {0: [0]}, checkpoint="./runs/A-seed0/policy")
    _report(tmp_path / "seed1.json", "A", (0,), {0: [1]}, checkpoint="runs/A-seed1/policy")
    out = tmp_path / "o.json"
    assert script.main(["--tasks", "A", "--base", str(tmp_path / "seed0.json"), str(tmp_path / "seed0_again.json"),
                        "--new", str(tmp_path / "seed1.json"), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["evaluations"]["pooled"]["A"]["base"]["trials"] == 20
    with pytest.raises(SystemExit, match=r"trial seed \d+ of A was run by two policies"):
        script.main(["--tasks", "A", "--base", str(tmp_path / "seed0.json"), str(tmp_path / "seed1.json"),
                     "--new", str(tmp_path / "seed1.json"), "--json", str(out)])
