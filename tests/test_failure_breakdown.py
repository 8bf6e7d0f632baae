"""benchmarks/failure_breakdown.py: failed trials sorted by memory errors, and the perfect-memory bound."""

from __future__ import annotations

import json

import pytest

from _benchmark_helpers import load_benchmark

fb = load_benchmark("failure_breakdown")


def _trial(success, **milestones):
    return {"success": success, "milestones": milestones}


def test_trials_are_counted_exactly_when_the_report_has_them(tmp_path):
    trials = [_trial(True, reopened_right=True, reopened_wrong=True),  # a success that erred first: not a failure
              _trial(False, reopened_wrong=True), _trial(False, reopened_right=True), _trial(False)]
    report = {"tasks": {"RetrieveOil": {"task": "RetrieveOil", "trials": 4, "successes": 1, "reached_decision": 3,
                                        "milestones": {"reopened_wrong": 2}, "per_trial": trials}}}
    path = tmp_path / "eval.json"
    path.write_text(json.dumps(report))
    row = fb.cell_breakdown(fb.load_cells(str(path))[0])
    assert (row["failed"], row["memory_failures"], row["failed_before_decision"], row["exact"]) == (3, 1, 1, True)
    summary = fb.summarise([row])
    assert summary["tasks"][0]["perfect_memory_bound"] == pytest.approx(2 / 4)
    assert "| RetrieveOil | 0.25 (1/4) | 3 | 1 | 2 (1) | 0.50 |" in fb.markdown(summary)


def test_counts_give_a_bound_that_follows_each_tasks_exclusive_flags():
    cook = {"task": "CookMeat", "trials": 20, "successes": 5, "reached_decision": 20,
            "milestones": {"off_early": 9, "off_on_time": 5, "off_late": 4}}
    assert fb.cell_breakdown(cook)["memory_failures"] == 13
    # a later burner error counts only where the vegetable went in on time (2 trials), not 7
    veg = {"task": "CookMeatAndVegetable", "trials": 20, "successes": 0, "reached_decision": 20,
           "milestones": {"add_early": 6, "add_late": 1, "off_before_adding": 2, "add_on_time": 2,
                          "off_early": 5, "off_late": 2}}
    assert fb.cell_breakdown(veg)["memory_failures"] == 9 + 2
    capped = {**cook, "successes": 15}  # never more than the failed trials
    assert fb.cell_breakdown(capped)["memory_failures"] == 5
    # an older cell without milestones: every failure may be memory's
    assert fb.cell_breakdown({**cook, "milestones": {}})["memory_failures"] == 15
    with pytest.raises(ValueError, match=r"lack \['off_late'\]"):
        fb.cell_breakdown({**cook, "milestones": {"off_early": 1}})
    # an evaluation that counted them itself is taken as counted
    counted = {**fb.cell_breakdown(cook), "memory_failures": 7, "exact": True}
    assert fb.cell_breakdown({**cook, "memory_failures": 7}) == counted
    with pytest.raises(ValueError, match="unknown task 'Stack'"):
        fb.cell_breakdown({**cook, "task": "Stack"})


def test_cells_are_picked_by_key_path_part_and_field_and_pooled_per_task(tmp_path, capsys):
    def cell(seed, stride, successes):
        return {"task": "WashAndReturnToOriginalSpot", "seed": seed, "stride": stride,
                "test": {"trials": 20, "successes": successes, "reached_decision": 19,
                         "milestones": {"put_down_wrong_spot": 2}}}
    path = tmp_path / "study.json"
    path.write_text(json.dumps({"arms": {"a": [cell(0, 4, 15), cell(1, 4, 13), cell(0, 8, 10)]}}))
    cells = fb.load_cells(f"{path}#arms.a", part="test", where={"stride": "4"})
    assert [c["successes"] for c in cells] == [15, 13]
    task = fb.summarise([fb.cell_breakdown(c) for c in cells])["tasks"][0]
    assert (task["cells"], task["trials"], task["memory_failures"], task["failed_before_decision"]) == (2, 40, 4, 2)
    assert task["perfect_memory_bound"] == pytest.approx(32 / 40)
    out = tmp_path / "out.json"
    assert fb.main([f"{path}#arms.a", "--part", "test", "--where", "stride=8", "--json", str(out), "--note", "x"]) == 0
    saved = json.loads(out.read_text())
    assert saved["note"] == "x" and saved["mean_perfect_memory_bound"] == pytest.approx(12 / 20)
    assert "(bound)" in capsys.readouterr().out
    with pytest.raises(ValueError, match="no key 'b'"):
        fb.load_cells(f"{path}#arms.b")
    with pytest.raises(ValueError, match="no cells with"):
        fb.load_cells(f"{path}#arms.a", where={"stride": "2"})
    with pytest.raises(FileNotFoundError, match="no such file"):
        fb.load_cells(str(tmp_path / "missing.json"))
