"""``prism experiment merge``: one table from grids that split a study across machines or sessions.

Cells may share a table only if their policies were trained and executed the same way. Where the
runs are on this machine that is checked on what was actually run: each run's resolved training
config (``config.yaml``) and its saved policy (model config and the instruction embedding it was
trained with), so an encoder picked by ``auto`` or ``PRISM_TEXT_ENCODER`` cannot slip through.
Where a run is not here (results copied from elsewhere), the grids' own statement of the training
must match instead: the recipe resolved with its overrides (``training``, which grids record since
2026-12-19, so ``--recipe lite`` and ``--recipe quickstart data.memory_stride=8 ...`` compare equal),
or for older grids the recipe name and override list. Evaluation seeds and trial counts may differ:
each cell keeps its own trials.
"""

from __future__ import annotations

import json
from pathlib import Path

from .evaluation.report import write_json
from .evaluation.runner import DEFAULT_CAMERA_SIZE
from .experiment import grid_tables, multitask_heading
from .seed_ensembles import ensemble_markdown
from .seed_selection import select_training_seeds, selection_markdown

# grid settings every merged grid must share: the data and how the policies act
MUST_MATCH = ("variant", "episodes", "collect_perturb", "encoder_id", "camera_size", "temporal_ensemble",
              "checkpoint", "select_on", "inference", "multitask")
# how the policies were trained, as the grid states it (checked when a run is not on this machine)
TRAINING = ("recipe", "overrides")
# settings that older grids did not record yet, and what they always were then
_DEFAULTS = {"encoder_id": "patch4", "camera_size": DEFAULT_CAMERA_SIZE, "temporal_ensemble": None, "checkpoint": "final",
             "select_on": [], "inference": "batched", "multitask": False}
# run settings that name the run or follow from its task (data.text_encoder is compared as resolved,
# the saved policy's, not as requested); train.py's RESUMABLE_CHANGES, which do not change a result, too
_PER_RUN = {"name", "seed", "data.path", "data.extra_paths", "data.text_encoder", "policy.action_dim",
            "policy.state_dim"}


# what a grid's declared training leaves out: how each run is named, seeded and stored, and its policy
_DECLARED_PER_RUN = {"name", "output_dir", "seed", "data.path", "data.extra_paths", "model.policy"}


def declared_training(run_config) -> dict:
    """A grid's statement of how it trains: its recipe resolved with the overrides, as dotted keys, without
    what differs per run (name, seed, data file, policy) or changes no result (train.py's RESUMABLE_CHANGES)."""
    from .train import RESUMABLE_CHANGES, flatten_config

    return {k: v for k, v in flatten_config(run_config.to_dict()).items()
            if k not in _DECLARED_PER_RUN and k not in RESUMABLE_CHANGES}


def _declared(grid: dict) -> dict | None:
    """A grid's declared training, with config fields added since it was written read as their
    defaults (as a resumed run reads its saved config.yaml)."""
    from .run_config import RunConfig

    if grid.get("training") is None:
        return None
    return {**declared_training(RunConfig.from_dict({})), **grid["training"]}


def _require_same_training(first_path: Path, first: dict, path: Path, grid: dict) -> None:
    """Grids whose runs are not all here: compare the resolved recipes where both grids recorded them."""
    if "training" in first and "training" in grid:
        a, b = _declared(first), _declared(grid)
        differ = _differences(a, b, a.keys() | b.keys())
        if differ:
            raise ValueError(f"{path} was trained differently from {first_path}, so its cells would not be "
                             "comparable in one table (their recipes, resolved with the overrides): " + "; ".join(differ))
    else:
        _require_same(first_path, first, path, grid, TRAINING, "trained")


def _setting(grid: dict, key: str):
    value = grid.get(key, _DEFAULTS.get(key))
    if key == "overrides" and value is not None:  # key=value pairs: the order of distinct keys does not matter
        value = dict(o.split("=", 1) if "=" in o else (o, None) for o in value)
    return value


def saved_recipe(checkpoint: str | None) -> dict | None:
    """What a run was trained with, resolved: its config.yaml and its saved policy's model config and
    instruction embedding; None where the run's folder is not on this machine."""
    from .policies.registry import policy_spec
    from .run_config import RunConfig
    from .train import RESUMABLE_CHANGES, flatten_config

    policy = Path(checkpoint) if checkpoint else None
    if policy is None or not (policy / "config.json").is_file() or not (policy.parent / "config.yaml").is_file():
        return None
    # through the config classes, so a field added after a run was made reads as its default
    run = RunConfig.load(policy.parent / "config.yaml").to_dict()
    run.pop("model")  # the saved policy's resolved config below says what the model was
    meta = json.loads((policy / "config.json").read_text())
    model = policy_spec(meta["policy"]).config_class.from_dict(meta.get("config", {})).to_dict()
    recipe = {**flatten_config(run), "policy": meta["policy"], **{f"policy.{k}": v for k, v in model.items()}}
    adapter = policy / "observation_adapter.json"
    if adapter.is_file():
        recipe["policy.text_encoder"] = json.loads(adapter.read_text()).get("text_encoder")
    return {k: v for k, v in recipe.items() if k not in _PER_RUN and k not in RESUMABLE_CHANGES}


def _load(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file; give the results.json that prism experiment grid wrote")
    try:
        grid = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); was it truncated? rerun the grid, it resumes") from None
    if not isinstance(grid, dict) or "cells" not in grid:
        raise ValueError(f"{path} is not a grid's results.json (no 'cells')")
    if "memory_steps" in grid:
        raise ValueError(f"{path} is a memory-scaling study's results.json; merge joins grids (prism experiment grid)")
    if "recipe" not in grid or "policies" not in grid:
        raise ValueError(f"{path} is from an unfinished grid (only its cells so far, not its settings); "
                         "rerun the same prism experiment grid command to finish it (done cells resume)")
    return grid


def _differences(a: dict, b: dict, keys) -> list[str]:
    return [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in sorted(keys) if a.get(k) != b.get(k)]


def _require_same(first_path: Path, first: dict, path: Path, grid: dict, keys, what: str) -> None:
    differ = [f"{k}: {_setting(first, k)!r} in {first_path} vs {_setting(grid, k)!r}" for k in keys
              if _setting(grid, k) != _setting(first, k)]
    if differ:
        raise ValueError(f"{path} was {what} differently from {first_path}, so its cells would not be comparable "
                         "in one table: " + "; ".join(differ))


def merge_grids(paths: list[Path], out: Path, policies: list[str] | None = None) -> dict:
    """Join finished grids' ``results.json`` into ``out/results.json`` and ``out/table.md``;
    ``policies``: keep only these policies' cells."""
    grids = [(Path(p), _load(Path(p))) for p in paths]
    if len(grids) < 2:
        raise ValueError("merge needs two or more results.json files")
    (first_path, first), cells, seen = grids[0], [], {}
    for path, grid in grids:
        _require_same(first_path, first, path, grid, MUST_MATCH, "collected or executed")
        if _setting(first, "multitask") and set(grid["tasks"]) != set(first["tasks"]):
            raise ValueError(f"{path} trained its multi-task policies on {', '.join(grid['tasks'])} and {first_path} "
                             f"on {', '.join(first['tasks'])}: policies trained on other task sets are other policies, "
                             "so their cells would not be comparable in one table")
        for c in grid["cells"]:
            if policies is not None and c["policy"] not in policies:
                continue
            key = (c["policy"], c["task"], c["seed"])
            if key in seen:
                raise ValueError(f"{c['policy']} on {c['task']} with training seed {c['seed']} is in both {seen[key]} "
                                 f"and {path}; merging would count its trials twice (drop one of the files)")
            seen[key] = path
            cells.append({**c, "source": str(path)})
    if not cells:
        raise ValueError(f"no cells of {policies} in these grids" if policies else "these grids have no cells")
    ensembles, ensembled = [], {}
    # seed ensembles add rows beside the cells and change none, so grids with and without them merge; each row was
    # evaluated where its members were and is carried over as it is (it names its own reduction)
    for path, grid in grids:
        for row in grid.get("ensembles") or []:
            if policies is not None and row["policy"] not in policies:
                continue
            key = (row["policy"], row["task"])
            if key in ensembled:
                raise ValueError(f"an ensemble of {row['policy']} on {row['task']} is in both {ensembled[key]} and "
                                 f"{path}; merge the grids' runs into one grid to ensemble all their seeds")
            ensembled[key] = path
            ensembles.append({**row, "source": str(path)})

    recipes = [saved_recipe(c.get("checkpoint")) for c in cells]
    if None in recipes:  # some runs are elsewhere: the grids' own statement of the training must agree
        for path, grid in grids:
            _require_same_training(first_path, first, path, grid)
    firsts: dict[str, tuple[dict, dict]] = {}
    for c, recipe in zip(cells, recipes):
        if recipe is None:
            continue
        first_cell, first_recipe = firsts.setdefault(c["policy"], (c, recipe))
        differ = _differences(first_recipe, recipe, first_recipe.keys() | recipe.keys())
        if differ:
            raise ValueError(f"{c['policy']} on {c['task']} ({c['source']}) was trained with other settings than on "
                             f"{first_cell['task']} ({first_cell['source']}): " + "; ".join(differ))

    table, md = grid_tables(cells)
    if _setting(first, "multitask"):
        md = multitask_heading(first["tasks"]) + md
    selection = select_training_seeds(cells)
    if selection:
        md += "\nTraining seed chosen on the validation seeds:\n\n" + selection_markdown(selection)
    if ensembles:
        md += "\nThe training seeds' policies acting as one:\n\n" + ensemble_markdown(ensembles)
    sources = {str(p): {"eval_seeds": g.get("eval_seeds"), "trials": g.get("trials"),
                        "overrides": g.get("overrides")} for p, g in grids}
    if len({json.dumps([v["eval_seeds"], v["trials"]]) for v in sources.values()}) > 1:
        print("note: the grids were evaluated on different seeds or trial counts; each cell keeps its own trials, "
              "so categories pool unequal trial counts")
    data = {"cells": cells, "categories": table, "markdown": md,
            "tasks": list(dict.fromkeys(c["task"] for c in cells)),
            "policies": list(dict.fromkeys(c["policy"] for c in cells)),
            "train_seeds": sorted({c["seed"] for c in cells}),
            **{k: _setting(first, k) for k in MUST_MATCH},
            # the grids' own statement where they agree (None where only the saved runs showed them equal)
            **{k: first.get(k) if all(_setting(g, k) == _setting(first, k) for _, g in grids) else None
               for k in TRAINING},
            "training": _declared(first) if all(_declared(g) == _declared(first) for _, g in grids) else None,
            "checked_on_saved_runs": None not in recipes, "selection": selection, "ensembles": ensembles,
            "sources": sources}
    Path(out).mkdir(parents=True, exist_ok=True)
    write_json(Path(out) / "results.json", data)
    (Path(out) / "table.md").write_text(md)
    print(md)
    return data
