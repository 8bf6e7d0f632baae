"""prism experiment merge: grids split across machines become one table, and only comparable ones do."""

from __future__ import annotations

import json

import pytest
import yaml

from prism.cli import main
from prism.grid_merge import merge_grids


def _grid(tmp_path, name, cells, **settings):
    grid = {"cells": cells, "tasks": sorted({c["task"] for c in cells}),
            "policies": sorted({c["policy"] for c in cells}), "train_seeds": [0], "eval_seeds": [0], "episodes": 50,
            "trials": 20, "variant": "lite", "recipe": "quickstart.yaml", "overrides": ["data.memory_stride=8"],
            "collect_perturb": 0.15, "encoder_id": "patch4", "temporal_ensemble": None, **settings}
    path = tmp_path / name / "results.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(grid))
    return path


def _cell(policy, task, successes, trials=20, seed=0):
    return {"policy": policy, "task": task, "seed": seed, "successes": successes, "trials": trials,
            "success": successes / trials, "reached_decision": trials, "milestones": {}}


def test_merge_pools_cells_of_split_grids_into_one_table(tmp_path, capsys):
    a = _grid(tmp_path, "a", [_cell("prism", "CookMeat", 8), _cell("prism", "WashAndReturnToContainer", 18)])
    # an older grid: no encoder_id / temporal_ensemble recorded (they were always patch4 / off then);
    # evaluated on two seeds, so its cell has 40 trials
    b = _grid(tmp_path, "b", [_cell("prism", "CookMeatAndVegetable", 4, trials=40)], eval_seeds=[1, 0])
    raw = json.loads(b.read_text())
    del raw["encoder_id"], raw["temporal_ensemble"]
    b.write_text(json.dumps(raw))

    data = merge_grids([a, b], tmp_path / "merged")
    prospective = data["categories"]["prism"]["prospective"]
    assert (prospective["successes"], prospective["trials"]) == (12, 60)
    assert data["categories"]["prism"]["average"]["success"] == pytest.approx((0.9 + 0.2) / 2)
    assert data["tasks"] == ["CookMeat", "WashAndReturnToContainer", "CookMeatAndVegetable"]
    assert data["cells"][2]["source"] == str(b)
    assert data["sources"][str(b)]["eval_seeds"] == [1, 0]
    assert "different seeds or trial counts" in capsys.readouterr().out
    saved = json.loads((tmp_path / "merged" / "results.json").read_text())
    assert saved["categories"] == data["categories"]
    assert "| CookMeatAndVegetable | 0.10 (4/40" in (tmp_path / "merged" / "table.md").read_text()


def test_merge_refuses_grids_trained_differently(tmp_path):
    a = _grid(tmp_path, "a", [_cell("prism", "CookMeat", 8)])
    b = _grid(tmp_path, "b", [_cell("prism", "RetrieveOil", 2)],
              overrides=["data.memory_stride=8", "model.prev_action_drop=1.0"])
    with pytest.raises(ValueError, match="trained differently.*overrides"):
        merge_grids([a, b], tmp_path / "merged")
    c = _grid(tmp_path, "c", [_cell("prism", "RetrieveOil", 2)], temporal_ensemble=0.1)
    with pytest.raises(ValueError, match="temporal_ensemble: None .* vs 0.1"):
        merge_grids([a, c], tmp_path / "merged")
    # evaluated with each environment alone against batched (a grid that does not say: written before
    # 2026-12-21, when every evaluation batched its environments)
    d = _grid(tmp_path, "d", [_cell("prism", "RetrieveOil", 2)], inference="alone")
    with pytest.raises(ValueError, match="inference: 'batched' .* vs 'alone'"):
        merge_grids([a, d], tmp_path / "merged")
    assert not (tmp_path / "merged").exists()
    e = _grid(tmp_path, "e", [_cell("prism", "CookMeat", 8)], inference="alone")
    assert merge_grids([d, e], tmp_path / "merged")["inference"] == "alone"



def test_merge_keeps_multitask_grids_apart_from_per_task_grids_and_other_task_sets(tmp_path):
    """One policy trained on several tasks is another policy than one per task, and than one trained on
    another task set: such cells never share a table. Multi-task grids split by seed merge."""
    two = [_cell("prism", "CookMeat", 8), _cell("prism", "RetrieveOil", 2)]
    per_task = _grid(tmp_path, "per_task", two)  # written before --multitask: read as False
    multi = _grid(tmp_path, "multi", two, multitask=True)
    with pytest.raises(ValueError, match="multitask: False .* vs True"):
        merge_grids([per_task, multi], tmp_path / "merged")
    other_set = _grid(tmp_path, "other_set", [_cell("prism", "CookMeat", 8, seed=1), _cell("prism", "RetrieveFruit", 3, seed=1)],
                      multitask=True)
    with pytest.raises(ValueError, match="trained its multi-task policies on CookMeat, RetrieveFruit .* other task sets"):
        merge_grids([multi, other_set], tmp_path / "merged")
    assert not (tmp_path / "merged").exists()
    seed1 = _grid(tmp_path, "seed1", [_cell("prism", "CookMeat", 6, seed=1), _cell("prism", "RetrieveOil", 4, seed=1)],
                  multitask=True)
    merged = merge_grids([multi, seed1], tmp_path / "merged")
    assert merged["multitask"] is True and len(merged["cells"]) == 4
    assert merged["markdown"].startswith("One policy per policy and training seed, trained on all 2 tasks together")

def test_merge_refuses_double_counting_and_unfinished_or_foreign_files(tmp_path):
    a = _grid(tmp_path, "a", [_cell("prism", "CookMeat", 8)])
    b = _grid(tmp_path, "b", [_cell("prism", "CookMeat", 5)])
    with pytest.raises(ValueError, match="training seed 0 is in both .* count its trials twice"):
        merge_grids([a, b], tmp_path / "merged")
    # a second training seed of the same cell is not a duplicate
    c = _grid(tmp_path, "c", [_cell("prism", "CookMeat", 5, seed=1)])
    assert merge_grids([a, c], tmp_path / "merged")["categories"]["prism"]["prospective"]["successes"] == 13

    unfinished = tmp_path / "u" / "results.json"
    unfinished.parent.mkdir()
    unfinished.write_text(json.dumps({"cells": [_cell("prism", "RetrieveOil", 1)]}))
    with pytest.raises(ValueError, match="unfinished grid"):
        merge_grids([a, unfinished], tmp_path / "m2")
    truncated = tmp_path / "t.json"
    truncated.write_text(a.read_text()[:40])
    with pytest.raises(ValueError, match="not valid JSON.*truncated"):
        merge_grids([a, truncated], tmp_path / "m2")
    scaling = tmp_path / "s.json"
    scaling.write_text(json.dumps({"cells": [], "memory_steps": [1, 2], "policy": "prism"}))
    with pytest.raises(ValueError, match="memory-scaling study"):
        merge_grids([a, scaling], tmp_path / "m2")
    with pytest.raises(FileNotFoundError, match="no such file"):
        merge_grids([a, tmp_path / "missing.json"], tmp_path / "m2")
    with pytest.raises(ValueError, match="two or more"):
        merge_grids([a], tmp_path / "m2")


def test_merge_from_the_command_line(tmp_path):
    a = _grid(tmp_path, "a", [_cell("prism", "CookMeat", 8), _cell("prism-nomem", "CookMeat", 2)])
    b = _grid(tmp_path, "b", [_cell("prism", "RetrieveOil", 4), _cell("prism-nomem", "RetrieveOil", 3)])
    assert main(["experiment", "merge", str(a), str(b), "--out", str(tmp_path / "m")]) == 0
    md = (tmp_path / "m" / "table.md").read_text()
    assert "| policy | prospective | spatial | average |" in md
    assert "| prism | 0.40 (8/20) | 0.20 (4/20) | 0.30 |" in md
    assert "| prism-nomem | 0.10 (2/20) | 0.15 (3/20) | 0.12 |" in md


def _saved_policy(tmp_path, name, text_encoder="minilm-l6-v2", max_steps=2000, **config):
    """A run folder as prism train leaves it: config.yaml (the resolved run config) and policy/."""
    folder = tmp_path / "runs" / name / "policy"
    folder.mkdir(parents=True)
    (folder.parent / "config.yaml").write_text(yaml.safe_dump(
        {"name": name, "output_dir": str(tmp_path / "runs"), "seed": 0, "model": {"policy": "prism"},
         "data": {"path": f"{name}.hdf5", "memory_stride": 8}, "train": {"max_steps": max_steps, "progress": True}}))
    (folder / "config.json").write_text(json.dumps(
        {"policy": "prism", "config_class": "PrismConfig",
         "config": {"d_model": 128, "prev_action_drop": 0.0, "action_dim": 11, "state_dim": 23, **config}}))
    (folder / "observation_adapter.json").write_text(json.dumps({"encoder_id": "patch4", "text_encoder": text_encoder}))
    return str(folder)


def test_merge_checks_the_saved_policies_where_they_are_on_this_machine(tmp_path):
    """The override list cannot show an instruction encoder picked by PRISM_TEXT_ENCODER or "auto";
    the saved policies can, so cells of one policy must have been trained with the same settings."""
    cook = _cell("prism", "CookMeat", 8) | {"checkpoint": _saved_policy(tmp_path, "cook")}
    oil = _cell("prism", "RetrieveOil", 2) | {"checkpoint": _saved_policy(tmp_path, "oil", text_encoder="hash-384")}
    a, b = _grid(tmp_path, "a", [cook]), _grid(tmp_path, "b", [oil])
    with pytest.raises(ValueError, match="other settings .*text_encoder: 'minilm-l6-v2' vs 'hash-384'"):
        merge_grids([a, b], tmp_path / "merged")
    # a different action or state size follows from the task, not from the recipe; a missing
    # checkpoint (results copied to another machine) is not checked
    fruit = _cell("prism", "RetrieveFruit", 5) | {"checkpoint": _saved_policy(tmp_path, "fruit", action_dim=12)}
    gone = _cell("prism", "RelocateBowls", 0) | {"checkpoint": str(tmp_path / "elsewhere" / "policy")}
    c = _grid(tmp_path, "c", [fruit, gone])
    assert len(merge_grids([a, c], tmp_path / "merged")["cells"]) == 3
    drop = _cell("prism", "RetrieveOil", 2) | {"checkpoint": _saved_policy(tmp_path, "drop", prev_action_drop=1.0)}
    with pytest.raises(ValueError, match="prev_action_drop: 0.0 vs 1.0"):
        merge_grids([a, _grid(tmp_path, "d", [drop])], tmp_path / "merged")


def test_merge_keeps_chosen_policies_and_ignores_override_order(tmp_path):
    a = _grid(tmp_path, "a", [_cell("prism", "CookMeat", 8), _cell("prism-nomem", "CookMeat", 1)],
              overrides=["data.memory_stride=8", "data.text_encoder=minilm"])
    b = _grid(tmp_path, "b", [_cell("prism", "RetrieveOil", 2)],
              overrides=["data.text_encoder=minilm", "data.memory_stride=8"])
    data = merge_grids([a, b], tmp_path / "merged", policies=["prism"])
    assert data["policies"] == ["prism"] and list(data["categories"]) == ["prism"]
    with pytest.raises(ValueError, match="no cells of"):
        merge_grids([a, b], tmp_path / "merged", policies=["lstm"])
    c = _grid(tmp_path, "c", [_cell("prism", "RetrieveFruit", 2)], overrides=["data.memory_stride=4"])
    with pytest.raises(ValueError, match="overrides"):
        merge_grids([a, c], tmp_path / "merged")


def test_merge_trusts_the_saved_runs_over_the_override_lists(tmp_path):
    """data.text_encoder=minilm written out, or left to "auto" (which picked MiniLM): the same training,
    so the grids merge; the same override lists but one run trained longer: refused."""
    cook = _cell("prism", "CookMeat", 8) | {"checkpoint": _saved_policy(tmp_path, "cook")}
    # a policy saved before normalize_language existed reads as its default (False)
    oil = _cell("prism", "RetrieveOil", 2) | {"checkpoint": _saved_policy(tmp_path, "oil", normalize_language=False)}
    a = _grid(tmp_path, "a", [cook], overrides=["data.memory_stride=8"])
    b = _grid(tmp_path, "b", [oil], overrides=["data.memory_stride=8", "data.text_encoder=minilm"])
    data = merge_grids([a, b], tmp_path / "merged")
    assert data["checked_on_saved_runs"] and data["overrides"] is None
    assert data["sources"][str(b)]["overrides"] == ["data.memory_stride=8", "data.text_encoder=minilm"]
    long = _cell("prism", "RetrieveFruit", 2) | {"checkpoint": _saved_policy(tmp_path, "long", max_steps=4000)}
    with pytest.raises(ValueError, match="train.max_steps: 2000 vs 4000"):
        merge_grids([a, _grid(tmp_path, "c", [long], overrides=["data.memory_stride=8"])], tmp_path / "m2")


def test_merge_compares_the_resolved_recipes_of_grids_whose_runs_are_elsewhere(tmp_path):
    """--recipe lite and --recipe quickstart with lite's two overrides train the same runs: their grids merge
    off this machine too; a grid whose resolved recipe differs in one field is refused, naming the field."""
    from prism.grid_merge import declared_training
    from prism.pipeline import check_training

    def training(recipe, overrides=()):
        return declared_training(check_training(["prism"], recipe, list(overrides))[0])

    lite_overrides = ["data.memory_stride=8", "data.text_encoder=minilm"]
    a = _grid(tmp_path, "a", [_cell("prism", "CookMeat", 8)], recipe="lite.yaml", overrides=[],
              training=training("lite"))
    b = _grid(tmp_path, "b", [_cell("prism", "RetrieveOil", 2)], overrides=lite_overrides,
              training=training("quickstart", lite_overrides))
    data = merge_grids([a, b], tmp_path / "merged")
    assert data["recipe"] is None and data["training"] == training("lite")  # the names differ, the recipe not
    assert data["training"]["data.memory_stride"] == 8 and "data.path" not in data["training"]

    c = _grid(tmp_path, "c", [_cell("prism", "RetrieveOil", 2)], recipe="lite_switches.yaml", overrides=[],
              training=training("lite_switches"))
    with pytest.raises(ValueError, match=r"resolved with the overrides\): model.normalize_language: None vs True"):
        merge_grids([a, c], tmp_path / "merged2")
    # a grid written before a config field existed (data.val_demos) reads it as its default
    old = {k: v for k, v in training("lite").items() if k != "data.val_demos"}
    e = _grid(tmp_path, "e", [_cell("prism", "RetrieveFruit", 5)], recipe="lite.yaml", overrides=[], training=old)
    assert merge_grids([a, e], tmp_path / "merged4")["training"] == training("lite")
    # an older grid without the record is compared on its recipe name and overrides, as before
    d = _grid(tmp_path, "d", [_cell("prism", "RetrieveOil", 2)], overrides=lite_overrides)
    with pytest.raises(ValueError, match="trained differently.*recipe: 'lite.yaml'"):
        merge_grids([a, d], tmp_path / "merged3")
