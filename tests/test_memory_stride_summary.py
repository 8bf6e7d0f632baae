"""benchmarks/memory_stride_summary.py: evaluations sorted by what their checkpoints say, paired by task."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from _benchmark_helpers import load_benchmark
from prism.evaluation.runner import RolloutConfig


def _script():
    return load_benchmark("memory_stride_summary")


def _policy(root: Path, name: str, task: str, stride: int, seed: int = 0) -> Path:
    run = root / "runs" / name
    (run / "policy").mkdir(parents=True)
    (run / "policy" / "training_data.json").write_text(json.dumps({"memory_stride": stride, "tasks": [task]}))
    (run / "config.yaml").write_text(yaml.safe_dump({"name": name, "seed": seed}))
    return run / "policy"


def _report(path: Path, policy: Path, task: str, successes: int, eval_seeds=(1,), trials: int = 20) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    seeds = RolloutConfig(task=task, trials=trials, seeds=tuple(eval_seeds)).trial_seeds()
    result = {"success": successes / trials, "successes": successes, "trials": trials, "reached_decision": trials,
              "milestones": {"item_grasped": successes}, "seeds": seeds}
    path.write_text(json.dumps({"policy": "prism", "checkpoint": str(policy), "tasks": {task: result}}))


def test_pairs_strides_by_task_and_role_whichever_command_wrote_the_evaluation(tmp_path):
    s4 = _policy(tmp_path / "g4", "RetrieveFruit-lite-prism-seed0", "RetrieveFruit", 4)
    s8 = _policy(tmp_path / "g8", "RetrieveFruit-lite-prism-seed0", "RetrieveFruit", 8)
    mb4 = _policy(tmp_path / "g4", "MicrowaveBreadsticks-lite-prism-seed0", "MicrowaveBreadsticks", 4)
    # grid evaluations on validation seed 1, in the runs' own folders
    _report(s4.parent / "eval" / "eval.json", s4, "RetrieveFruit", 12)
    _report(s8.parent / "eval" / "eval.json", s8, "RetrieveFruit", 8)
    _report(mb4.parent / "eval" / "eval.json", mb4, "MicrowaveBreadsticks", 10)  # no stride 8: not in the means
    # prism eval --json on test seed 0, in another folder
    _report(tmp_path / "t4" / "RetrieveFruit.json", s4, "RetrieveFruit", 10, eval_seeds=(0,))
    _report(tmp_path / "t8" / "RetrieveFruit.json", s8, "RetrieveFruit", 6, eval_seeds=(0,))
    (tmp_path / "t8" / "notes.json").write_text(json.dumps({"anything": 1}))  # not an evaluation: ignored
    # a second training seed at stride 4 only: its own row, outside the paired means
    rf4_seed1 = _policy(tmp_path / "g4", "RetrieveFruit-lite-prism-seed1", "RetrieveFruit", 4, seed=1)
    _report(rf4_seed1.parent / "eval" / "eval.json", rf4_seed1, "RetrieveFruit", 16)
    out = tmp_path / "summary.json"
    folders = [str(tmp_path / f) for f in ("g4", "g8", "t4", "t8")]
    assert _script().main([*folders, "--json", str(out), "--note", "machine=a test"]) == 0
    data = json.loads(out.read_text())
    assert data["machine"] == "a test"
    cells = {(c["task"], c["memory_stride"]): c for c in data["cells"]}
    cells = {(c["task"], c["memory_stride"]): c for c in data["cells"] if c["training_seed"] == 0}
    assert set(cells) == {("RetrieveFruit", 4), ("RetrieveFruit", 8), ("MicrowaveBreadsticks", 4)}
    assert "| RetrieveFruit, training seed 1 | not run | 0.80 (16/20) | not run | not run |" in data["markdown"]
    rf4 = cells["RetrieveFruit", 4]
    assert (rf4["validation"]["successes"], rf4["test"]["successes"], rf4["training_seed"]) == (12, 10, 0)
    assert "test" not in cells["MicrowaveBreadsticks", 4]
    assert data["paired_means"]["validation"] == {"tasks": ["RetrieveFruit"], "stride 8": 0.4, "stride 4": 0.6}
    assert data["paired_means"]["test"] == {"tasks": ["RetrieveFruit"], "stride 8": 0.3, "stride 4": 0.5}
    md = data["markdown"]
    assert "| RetrieveFruit | 0.40 (8/20) | 0.60 (12/20) | 0.30 (6/20) | 0.50 (10/20) |" in md
    assert "| MicrowaveBreadsticks | not run | 0.50 (10/20) | not run | not run |" in md
    assert "| **mean over the single-policy rows run at both strides** | **0.40** (1 rows) | **0.60** (1 rows) |" in md
    # the stride is chosen per task on validation and reported on test
    assert data["chosen_on_validation"]["tasks"] == [{"task": "RetrieveFruit", "stride": 4, "validation": 0.6,
                                                      "test": 0.5, "test_stride_8": 0.3}]
    assert "| RetrieveFruit | 4 | 0.60 | 0.50 | 0.30 |" in md


def test_a_validation_tie_keeps_the_recipe_stride():
    cells = [{"task": "CookMeat", "memory_stride": s, "validation": {"success": 0.25}, "test": {"success": t}}
             for s, t in ((8, 0.3), (4, 0.6))]
    choice = _script().chosen_on_validation(cells)
    assert [(r["stride"], r["test"]) for r in choice["tasks"]] == [(8, 0.3)] and choice["test_mean"] == 0.3


def test_pooled_seeds_duplicates_and_missing_runs_are_refused(tmp_path):
    s4 = _policy(tmp_path / "g", "RetrieveFruit-lite-prism-seed0", "RetrieveFruit", 4)
    _report(tmp_path / "e" / "pooled.json", s4, "RetrieveFruit", 12, eval_seeds=(0, 1))
    with pytest.raises(ValueError, match="pools evaluation seeds"):
        _script().summarize([tmp_path / "e"])
    _report(tmp_path / "e" / "pooled.json", s4, "RetrieveFruit", 12)
    _report(tmp_path / "e" / "again.json", s4, "RetrieveFruit", 11)
    with pytest.raises(ValueError, match="two validation evaluations"):
        _script().summarize([tmp_path / "e"])
    _report(tmp_path / "lost" / "x.json", tmp_path / "elsewhere" / "policy", "RetrieveFruit", 1)
    with pytest.raises(FileNotFoundError, match="has no training_data.json"):
        _script().summarize([tmp_path / "lost"])
    with pytest.raises(FileNotFoundError, match="no such folder"):
        _script().summarize([tmp_path / "nowhere"])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "cut.json").write_text('{"checkpoint": "a", "tas')
    with pytest.raises(ValueError, match="not valid JSON"):
        _script().summarize([tmp_path / "bad"])


def test_rows_of_several_training_seeds_are_also_averaged_per_seed():
    def cell(task, stride, seed, val, test):
        return {"task": task, "memory_stride": stride, "training_seed": seed,
                "validation": {"success": val, "successes": int(val * 20), "trials": 20},
                "test": {"success": test, "successes": int(test * 20), "trials": 20}}

    cells = [cell("RetrieveOil", 8, 0, 0.35, 0.25), cell("RetrieveOil", 4, 0, 0.10, 0.20),
             cell("CookMeat", 8, 0, 0.25, 0.30), cell("CookMeat", 4, 0, 0.25, 0.55),
             cell("RetrieveOil", 8, 1, 0.40, 0.30), cell("RetrieveOil", 4, 1, 0.20, 0.50)]
    means = _script().paired_means(cells)
    assert means["test"]["tasks"] == ["CookMeat", "RetrieveOil", "RetrieveOil, training seed 1"]
    assert means["test"]["stride 4"] == pytest.approx((0.20 + 0.55 + 0.50) / 3, abs=1e-4)
    by_seed = means["test"]["by_training_seed"]
    assert by_seed["0"] == {"tasks": ["CookMeat", "RetrieveOil"], "stride 8": 0.275, "stride 4": 0.375}
    assert by_seed["1"] == {"tasks": ["RetrieveOil, training seed 1"], "stride 8": 0.3, "stride 4": 0.5}
    md = _script().markdown(cells)
    assert "| mean over training seed 0's rows | 0.30 (2 rows) | 0.17 (2 rows) | 0.28 (2 rows) | 0.38 (2 rows) |" in md
    assert "| mean over training seed 1's rows | 0.40 (1 rows) | 0.20 (1 rows) | 0.30 (1 rows) | 0.50 (1 rows) |" in md
    # one training seed only: no per-seed breakdown
    assert "by_training_seed" not in _script().paired_means(cells[:4])["test"]


def test_an_ensemble_evaluation_is_its_own_row_named_by_its_members_seeds(tmp_path):
    def policies(stride):
        return [_policy(tmp_path / f"g{stride}", f"RetrieveOil-lite-prism-seed{s}", "RetrieveOil", stride, seed=s)
                for s in (0, 1)]

    p4, p8 = policies(4), policies(8)
    for stride, members, val, test in ((4, p4, 6, 9), (8, p8, 8, 7)):
        for role_seed, k in ((1, val), (0, test)):
            f = tmp_path / "ens" / f"RetrieveOil-stride{stride}-seed{role_seed}.json"
            _report(f, members[0], "RetrieveOil", k, eval_seeds=(role_seed,))
            data = json.loads(f.read_text())
            data |= {"checkpoint": ", ".join(map(str, members)), "ensemble": [str(m) for m in members]}
            f.write_text(json.dumps(data))
        for member, k in zip(members, (5, 4)):
            _report(member.parent / "eval" / "eval.json", member, "RetrieveOil", k)
            _report(tmp_path / f"t{stride}" / f"{member.parent.name}.json", member, "RetrieveOil", k, eval_seeds=(0,))
    data = _script().summarize([tmp_path / f for f in ("g4", "g8", "t4", "t8", "ens")])
    ens = [c for c in data["cells"] if c["training_seed"] == "0+1"]
    assert [(c["memory_stride"], c["validation"]["successes"], c["test"]["successes"]) for c in ens] == [(8, 8, 7),
                                                                                                       (4, 6, 9)]
    assert "| RetrieveOil, training seeds 0+1 as one | 0.40 (8/20) | 0.30 (6/20) | 0.35 (7/20) | 0.45 (9/20) |" \
        in data["markdown"]
    means = data["paired_means"]["test"]
    # the single policies' mean leaves the ensemble out; the ensemble is its own group
    assert means["tasks"] == ["RetrieveOil", "RetrieveOil, training seed 1"]
    assert means["stride 4"] == pytest.approx(0.225) and set(means["by_training_seed"]) == {"0", "1", "0+1"}
    assert means["by_training_seed"]["0+1"] == {"tasks": ["RetrieveOil, training seeds 0+1 as one"],
                                                "stride 8": 0.35, "stride 4": 0.45}
    assert "| mean over training seeds 0+1 as one's rows |" in data["markdown"]
    assert [r["task"] for r in data["chosen_on_validation"]["tasks"]] == ["RetrieveOil", "RetrieveOil, training seed 1"]
    # members at different strides cannot pair
    bad = tmp_path / "bad" / "mixed.json"
    _report(bad, p4[0], "RetrieveOil", 3)
    bad.write_text(json.dumps(json.loads(bad.read_text()) | {"ensemble": [str(p4[0]), str(p8[1])]}))
    with pytest.raises(ValueError, match=r"memory strides \[4, 8\]"):
        _script().summarize([tmp_path / "bad"])
