"""benchmarks/probe_onset.py and timing_by_duration.py: onsets are found where they are, and only there;
trial outcomes are classified from their milestones."""

from __future__ import annotations

import numpy as np

from _benchmark_helpers import load_benchmark

_load = load_benchmark


probe = _load("probe_onset")
timing = _load("timing_by_duration")
instruction_probe = _load("probe_instruction")


def test_transitions_find_each_hold_and_its_onset():
    #               reach............ hold......... push  retreat  hold.... push
    motion = np.array([.3, .2, .15, .01, .0, .02, .01, .05, .3, .25, .0, .0, .01, .4])
    assert probe.transitions(motion, hold=0.03, move=0.1, min_hold=3) == [(3, 8), (10, 13)]


def test_short_pauses_and_holds_that_never_end_are_not_transitions():
    motion = np.array([.3, .01, .01, .3, .2, .0, .0, .0, .0])
    # the two-step pause is shorter than min_hold; the final hold has no onset before the end
    assert probe.transitions(motion, hold=0.03, move=0.1, min_hold=3) == []
    assert probe.transitions(motion, hold=0.03, move=0.1, min_hold=2) == [(1, 3)]


def test_first_move_counts_from_the_hold_start():
    pred = np.array([.3, .0, .0, .2, .0, .5])
    assert probe.first_move(pred, 1, move=0.1) == 3   # an early move during the hold counts
    assert probe.first_move(pred, 4, move=0.1) == 5
    assert probe.first_move(np.zeros(4), 0, move=0.1) is None


def test_summary_buckets_errors():
    rows = [{"transition": 0, "memory_class": 1, "a": {"error": e}, "b": {"error": e}} for e in (-2, 0, 1, 1, 3, None)]
    rows = [{**r, "with_previous_action": r["a"], "previous_action_hidden": r["b"]} for r in rows]
    s = probe.summarize(rows)["with_previous_action"]["transition 0, class 1"]
    assert (s["n"], s["early"], s["on_the_step"], s["one_late"], s["later"], s["never"]) == (6, 1, 1, 2, 1, 1)
    assert s["mean_error"] == np.mean([-2, 0, 1, 1, 3])


def test_trial_outcomes_come_from_the_milestones():
    on = {"burner_on": True}
    assert timing.outcome({**on, "burner_off": True, "off_late": True}, "off", "burner_off") == "late"
    assert timing.outcome({**on, "burner_off": True, "off_on_time": True}, "off", "burner_off") == "on_time"
    assert timing.outcome({**on, "burner_off": False}, "off", "burner_off") == "never"
    assert timing.outcome({"burner_on": False}, "off", "burner_off") == "never_on"
    assert timing.outcome({**on, "veg_added": True, "add_early": True, "off_late": True}, "add", "veg_added") == "early"


def test_instruction_spread_measures_distances_as_the_policy_standardises_them():
    e = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    raw = instruction_probe.instruction_spread(e)
    assert raw["instructions"] == 3 and raw["mean_distance"] == np.mean([3.0, 4.0, 5.0])
    assert raw["mean_norm"] == np.mean([0.0, 3.0, 4.0])
    # statistics with a wide spread in a dimension (other tasks' instructions) crowd these together
    wide = instruction_probe.instruction_spread(e, mean=np.zeros(2), std=np.array([3.0, 4.0]))
    assert wide["mean_distance"] == np.mean([1.0, 1.0, np.sqrt(2.0)])
