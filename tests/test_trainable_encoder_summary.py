"""benchmarks/trainable_encoder_summary.py: paired runs and their evaluations, read from one folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from _benchmark_helpers import load_benchmark


def _script():
    return load_benchmark("trainable_encoder_summary")


def _run(root: Path, name: str, losses: list[float], speeds: list[float], parameters: int = 1000) -> None:
    run = root / "runs" / name
    run.mkdir(parents=True)
    (run / "metrics.jsonl").write_text("".join(json.dumps({"step": 20 * (i + 1), "loss": loss, "timesteps_per_s": s})
                                               + "\n" for i, (loss, s) in enumerate(zip(losses, speeds))))
    (run / "run_info.json").write_text(json.dumps({"parameters": parameters}))


def _eval(root: Path, name: str, task: str, successes: int, trials: int = 20) -> None:
    folder = root / "eval" / name
    folder.mkdir(parents=True)
    result = {"success": successes / trials, "successes": successes, "trials": trials,
              "milestones": {"item_grasped": successes + 1}}
    (folder / "eval.json").write_text(json.dumps({"tasks": {task: result}}))


def test_pairs_runs_with_their_validation_and_test_evaluations(tmp_path):
    _run(tmp_path, "RetrieveFruit-patch4", [0.3, 0.1], [900, 1000])
    _run(tmp_path, "RetrieveFruit-cnn", [0.9, 0.4, 0.2, 0.1, 0.1, 0.2], [200, 220, 210, 200, 230, 220], parameters=5000)
    _run(tmp_path, "scratch", [0.5], [1])  # not <Task>-<arm>: ignored
    _eval(tmp_path, "RetrieveFruit-patch4-seed1", "RetrieveFruit", 10)
    _eval(tmp_path, "RetrieveFruit-patch4-seed0", "RetrieveFruit", 7)
    _eval(tmp_path, "RetrieveFruit-patch4-seed0-px128", "RetrieveFruit", 9)  # another setting, kept apart
    _eval(tmp_path, "RetrieveFruit-cnn-seed1", "RetrieveFruit", 4)
    out = tmp_path / "summary.json"
    assert _script().main([str(tmp_path), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    cells = {(c["task"], c["arm"]): c for c in data["cells"]}
    assert set(cells) == {("RetrieveFruit", "patch4"), ("RetrieveFruit", "cnn")}
    cnn = cells["RetrieveFruit", "cnn"]
    # the final loss is the mean of the last five logged values, without the first
    assert (cnn["parameters"], cnn["steps"], cnn["final_loss"], cnn["timesteps_per_s"]) == (5000, 120, 0.2, 215)
    assert [(e["role"], e["successes"]) for e in cnn["evaluations"]] == [("validation", 4)]
    patch4 = cells["RetrieveFruit", "patch4"]["evaluations"]
    assert sorted((e["eval_seed"], e["tag"] or "", e["successes"]) for e in patch4) == [(0, "", 7), (0, "px128", 9),
                                                                                         (1, "", 10)]
    md = data["markdown"]
    assert "| RetrieveFruit | patch4 | 0.50 (10/20) | 0.35 (7/20) | 0.200 | 950 |" in md
    assert "| RetrieveFruit | cnn | 0.20 (4/20) | not run |" in md


def test_a_misnamed_evaluation_folder_is_refused(tmp_path):
    _run(tmp_path, "RetrieveFruit-cnn", [0.4], [200])
    _eval(tmp_path, "RetrieveFruit-cnn-validation", "RetrieveFruit", 4)
    with pytest.raises(ValueError, match="is not named <Task>-<arm>-seed<S>"):
        _script().summarize(tmp_path)
