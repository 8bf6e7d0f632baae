"""`prism compare`: evaluations side by side, Wilson intervals and the paired McNemar test."""

from __future__ import annotations

import json
import math

import pytest

from prism.cli import main as prism_main
from prism.evaluate import write_report
from prism.evaluation.compare import (CompareError, compare, figure, load_evaluation, markdown, mcnemar_exact_p,
                                      paired_difference, wilson_interval)
from prism.evaluation.runner import RolloutConfig, RolloutResult, TrialResult


def _write_eval(folder, task, outcomes, seed=0, milestones=None, errors=(), tasks=None, memory=False):
    """An evaluation JSON through the evaluator's own writer: trial i of evaluation ``seed`` succeeds
    where outcomes[i]; trials listed in ``errors`` crashed; ``memory``: each failure erred in memory
    (else the trials do not say, as before the evaluator counted memory errors)."""
    results = []
    for name, outs in (tasks or {task: outcomes}).items():
        trials = [TrialResult(seed=s, success=bool(o) and i not in errors, steps=100,
                              error="crashed" if i in errors else None, reached_decision=bool(o),
                              milestones={"first": bool(o), "second": False, **(milestones or {})},
                              memory_error=(not o) if memory else None)
                  for i, (s, o) in enumerate(zip(RolloutConfig(task=name, trials=len(outs), seeds=(seed,)).trial_seeds(), outs))]
        results.append(RolloutResult(name, "lite", "policy", trials))
    folder.mkdir(parents=True, exist_ok=True)
    write_report(results, folder, folder / "eval.json", "prism", str(folder / "policy"), 8)
    return folder / "eval.json"


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)
    lo, hi = wilson_interval(10, 20)
    assert (lo, hi) == pytest.approx((0.2993, 0.7007), abs=1e-4)
    lo, hi = wilson_interval(20, 20)
    assert lo == pytest.approx(0.8389, abs=1e-4) and hi == 1.0
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


def test_mcnemar_exact_p():
    assert mcnemar_exact_p(0, 0) == 1.0
    assert mcnemar_exact_p(5, 0) == pytest.approx(2 / 32)
    assert mcnemar_exact_p(0, 6) == pytest.approx(2 / 64)
    assert mcnemar_exact_p(3, 3) == 1.0
    assert mcnemar_exact_p(2, 7) == pytest.approx(mcnemar_exact_p(7, 2))
    assert mcnemar_exact_p(2, 7) == pytest.approx(2 * (1 + 9 + 36) / 512)


def test_paired_difference_counts_discordant_trials_and_skips_crashes(tmp_path):
    a = load_evaluation(f"a={_write_eval(tmp_path / 'a', 'CookMeat', [1, 1, 0, 0, 1, 0])}")
    b = load_evaluation(f"b={_write_eval(tmp_path / 'b', 'CookMeat', [0, 1, 1, 1, 1, 0], errors=(5,))}")
    d = paired_difference(a.tasks["CookMeat"], b.tasks["CookMeat"])
    assert d["paired_trials"] == 5  # trial 5 crashed in b: it has no outcome to pair
    assert (d["only_first"], d["only_second"]) == (1, 2)
    assert d["p_value"] == pytest.approx(mcnemar_exact_p(1, 2))
    assert d["difference"] == pytest.approx(4 / 5 - 3 / 6)
    other = load_evaluation(str(_write_eval(tmp_path / "c", "CookMeat", [1, 1], seed=1)))
    assert paired_difference(a.tasks["CookMeat"], other.tasks["CookMeat"])["paired_trials"] == 0


def test_compare_table_and_cli(tmp_path, capsys):
    first = _write_eval(tmp_path / "base", "CookMeat", [1, 0, 0, 0], milestones={"late": True}, memory=True)
    second = _write_eval(tmp_path / "new", "CookMeat", [1, 1, 1, 0])
    other_seed = _write_eval(tmp_path / "val", "CookMeat", [1, 1, 0, 0], seed=1)
    other_seed_new = _write_eval(tmp_path / "val_new", "CookMeat", [0, 1, 0, 0], seed=1)
    out = tmp_path / "cmp.json"
    assert prism_main(["compare", f"base={first}", f"val={other_seed}", f"new={second.parent}",
                       f"val_new={other_seed_new}", "--json", str(out), "--note", "2-core test box"]) == 0
    printed = capsys.readouterr().out
    assert "| base | 0.25 (1/4) |" in printed and "| new | 0.75 (3/4) |" in printed
    # failed in memory: counted by the evaluator, n/a for an evaluation that did not count them
    assert "| 1/4 | 3/3 | 0 |" in printed and "| 3/4 | n/a | 0 |" in printed
    # each against the first on its own evaluation seeds: test with test, validation with validation
    assert "| new vs base | +0.50 | 4 | 0 | 2 | 0.500 |" in printed
    assert "| val_new vs val | -0.25 | 4 | 1 | 0 | 1.000 |" in printed
    assert "val vs base" not in printed
    # milestones: the union in order, n/a where an evaluation lacks one
    assert "| evaluation | first | second | late |" in printed and "| new | 3/4 | 0/4 | n/a |" in printed
    saved = json.loads(out.read_text())
    assert saved["note"] == "2-core test box"
    with pytest.raises(SystemExit, match="give --json PATH too"):  # a note nothing would keep
        prism_main(["compare", str(first), "--note", "lost"])
    rows = saved["tasks"]["CookMeat"]["rows"]
    assert [r["label"] for r in rows] == ["base", "val", "new", "val_new"]
    assert [r["eval_seeds"] for r in rows] == [[0], [1], [0], [1]]
    assert [(d["label"], d["first"]) for d in saved["tasks"]["CookMeat"]["against_first"]] == \
        [("new", "base"), ("val_new", "val")]
    assert rows[0]["interval95"] == pytest.approx(list(wilson_interval(1, 4)))


def test_compare_plot_draws_each_rate_with_its_interval(tmp_path):
    base = _write_eval(tmp_path / "base", "CookMeat", [1, 0, 0, 0])
    new = _write_eval(tmp_path / "new", "CookMeat", [1, 1, 1, 0])
    oil = _write_eval(tmp_path / "oil", "RetrieveOil", [0, 0])
    result = compare([load_evaluation(f"base={base}"), load_evaluation(f"new={new}"), load_evaluation(f"oil={oil}")])
    fig = figure(result)
    cook, retrieve = fig.axes
    assert cook.get_title(loc="left") == "CookMeat" and retrieve.get_title(loc="left") == "RetrieveOil"
    assert [t.get_text() for t in cook.get_yticklabels()] == ["new", "base"]  # the first on top
    assert [b.get_width() for b in cook.patches] == pytest.approx([0.75, 0.25])
    lo, hi = wilson_interval(3, 4)
    segments = cook.collections[0].get_segments()  # the error bars, in bar order
    assert [segments[0][0][0], segments[0][1][0]] == pytest.approx([lo, hi])
    assert [b.get_width() for b in retrieve.patches] == [0.0]
    out = tmp_path / "plots" / "cmp.png"
    assert prism_main(["compare", f"base={base}", f"new={new}", "--plot", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_means_over_tasks_and_unshared_tasks(tmp_path):
    both = load_evaluation(str(_write_eval(tmp_path / "two", None, None,
                                           tasks={"CookMeat": [1, 1], "RetrieveOil": [0, 1]})))
    one = load_evaluation(f"one={_write_eval(tmp_path / 'one', 'RetrieveOil', [1, 1])}")
    result = compare([both, one])
    assert list(result["tasks"]) == ["CookMeat", "RetrieveOil"]
    assert [r["label"] for r in result["tasks"]["CookMeat"]["rows"]] == [both.label]
    assert result["tasks"]["CookMeat"]["against_first"] == []
    assert result["means"] == {both.label: {"mean_success": pytest.approx(0.75), "tasks": 2}}
    assert "### RetrieveOil" in markdown(result)


def test_one_label_spans_evaluations_of_different_tasks(tmp_path):
    """A policy evaluated a task at a time: one label over its files, with its mean over all of them."""
    cook = _write_eval(tmp_path / "cook", "CookMeat", [1, 1, 1, 0])
    oil = _write_eval(tmp_path / "oil", "RetrieveOil", [0, 1])
    base = _write_eval(tmp_path / "base", "RetrieveOil", [0, 0])
    result = compare([load_evaluation(f"base={base}"), load_evaluation(f"prism={cook}"),
                      load_evaluation(f"prism={oil}")])
    assert [r["path"] for r in result["tasks"]["RetrieveOil"]["rows"]] == [str(base), str(oil)]
    assert [d["label"] for d in result["tasks"]["RetrieveOil"]["against_first"]] == ["prism"]
    assert result["means"] == {"prism": {"mean_success": pytest.approx((0.75 + 0.5) / 2), "tasks": 2}}
    with pytest.raises(CompareError, match="'prism' names two evaluations of RetrieveOil"):
        compare([load_evaluation(f"prism={oil}"), load_evaluation(f"prism={base}")])


def test_bad_inputs_say_what_is_wrong(tmp_path):
    with pytest.raises(CompareError, match="no evaluation at"):
        load_evaluation(str(tmp_path / "missing.json"))
    bad = tmp_path / "bad.json"
    bad.write_text('{"tasks": {"CookMeat": ')
    with pytest.raises(CompareError, match="not valid JSON"):
        load_evaluation(f"x={bad}")
    bad.write_text(json.dumps({"loss": 0.1}))
    with pytest.raises(CompareError, match="no 'tasks' results"):
        load_evaluation(str(bad))
    bad.write_text(json.dumps({"tasks": {"CookMeat": {"success": 0.5}}}))
    with pytest.raises(CompareError, match="lacks successes, trials"):
        load_evaluation(str(bad))
    path = _write_eval(tmp_path / "e", "CookMeat", [1])
    with pytest.raises(CompareError, match="name each one"):
        compare([load_evaluation(f"same={path}"), load_evaluation(f"same={path}")])
    with pytest.raises(SystemExit, match="prism compare: .*no evaluation"):
        prism_main(["compare", str(tmp_path / "nowhere")])


def test_eval_batching_summary_pairs_trials_by_seed(tmp_path, capsys):
    """benchmarks/eval_batching_summary.py: the same checkpoint batched and alone, flips counted each way."""
    from _benchmark_helpers import load_benchmark

    summary = load_benchmark("eval_batching_summary")
    batched = _write_eval(tmp_path / "b", "CookMeat", [1, 1, 0, 0])
    alone = _write_eval(tmp_path / "a", "CookMeat", [1, 0, 1, 1])
    steps = json.loads(alone.read_text())
    steps["tasks"]["CookMeat"]["per_trial"][0]["steps"] = 90  # a trial that ends the same way, sooner
    alone.write_text(json.dumps(steps))
    result = summary.summarise([(str(batched), str(alone))])
    pair = result["pairs"][0]
    assert (pair["successes_batched"], pair["successes_alone"], pair["trials"]) == (2, 3, 4)
    assert (pair["only_batched"], pair["only_alone"], pair["other_length"]) == (1, 2, 1)
    assert pair["p_value"] == pytest.approx(mcnemar_exact_p(1, 2))
    assert result["total"]["only_alone"] == 2
    out = tmp_path / "summary.json"
    assert summary.main([f"{batched},{alone}", f"{batched},{alone}", "--json", str(out), "--note", "here"]) == 0
    saved = json.loads(out.read_text())
    assert saved["note"] == "here" and saved["total"]["trials"] == 8
    assert "| **all** |" in capsys.readouterr().out
    with pytest.raises(ValueError, match="a pair is one checkpoint on one task"):
        summary.compare_pair(str(batched), str(_write_eval(tmp_path / "o", "RetrieveOil", [1])))
