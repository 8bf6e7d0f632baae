"""Experiments: a grid of tasks x policies x training seeds, and scaling studies over memory n and
over the number of demonstrations.

    prism experiment grid --tasks CookMeat WashAndReturnToContainer --policies prism prism-nomem lstm \\
        --seeds 0 1 --episodes 50 --trials 20 --out outputs/grid
    prism experiment scaling --task CookMeat --n 1 2 4 8 16 32 --out outputs/scaling
    prism experiment demos --task CookMeat --demos 25 50 100 --out outputs/demos
    prism experiment merge outputs/grid_a/results.json outputs/grid_b/results.json --out outputs/grid

Every cell goes through the same pipeline (collect -> feature cache -> train -> closed-loop
eval; see prism.pipeline), so cells differ only in what the grid varies. Each cell resumes.
Outputs: ``results.json`` (every cell with trial counts), ``table.md`` (policy x category, the
paper's layout, pooled over tasks and seeds) and, for the scaling studies, ``scaling.png``. ``merge`` joins
grids that split one study across machines or sessions into one table, refusing cells that
were trained or executed differently.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from .evaluation.report import milestone_table, write_json
from .evaluation.runner import DEFAULT_CAMERA_SIZE


def _cell_row(policy: str, task: str, policy_dir, result: dict, seed: int, seconds_train: float,
              seconds_eval: float, extra: dict | None = None) -> dict:
    return {"policy": policy, "task": task, "seed": seed, "success": result["success"],
            "successes": result["successes"], "trials": result["trials"],
            "reached_decision": result.get("reached_decision"), "milestones": result.get("milestones", {}),
            "memory_failures": result.get("memory_failures"), "checkpoint": str(policy_dir),
            "seconds_train": seconds_train, "seconds_eval": seconds_eval, **(extra or {})}


CHECKPOINTS = ("final", "best-val")


def _eval_folder(temporal_ensemble: float | None, checkpoint: str = "final", validation: bool = False,
                 batched_inference: bool = False) -> str:
    """A run's evaluation folder: one per execution setting, evaluated policy and seed set (test or
    validation), so a second setting never overwrites the first."""
    name = "eval" if checkpoint == "final" else "eval-bestval"
    name = name if temporal_ensemble is None else f"{name}-te{temporal_ensemble:g}"
    name = f"{name}-batched" if batched_inference else name
    return f"{name}-select" if validation else name


def check_checkpoint_choice(checkpoint: str, run_config) -> None:
    """``best-val`` evaluates each run's ``policy_best_val/``: the runs must hold demonstrations out."""
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"--checkpoint must be one of {list(CHECKPOINTS)}, got {checkpoint!r}")
    if checkpoint == "best-val" and not run_config.data.val_demos:
        raise ValueError("--checkpoint best-val evaluates the policy with the lowest validation loss, but the "
                         "recipe holds no demonstrations out: add the override data.val_demos=K (e.g. 5)")


def _selected_policy(policy_dir: Path, checkpoint: str) -> tuple[Path, dict]:
    """The policy folder to evaluate and what it is (for best-val: the step and loss it was kept at)."""
    if checkpoint == "final":
        return Path(policy_dir), {}
    from .train import BEST_POLICY, VALIDATION_FILE

    best = Path(policy_dir).parent / BEST_POLICY
    record = json.loads((best / VALIDATION_FILE).read_text())
    return best, {"best_val_step": record["step"], "best_val_loss": record["val_loss"]}


def category_rows(cells: list[dict]) -> dict[str, dict[str, dict]]:
    """policy -> category -> pooled {successes, trials, success}; plus an 'average' over categories."""
    from .evaluate import task_category

    table: dict[str, dict[str, dict]] = {}
    for c in cells:
        cat = task_category(c["task"])
        d = table.setdefault(c["policy"], {}).setdefault(cat, {"successes": 0, "trials": 0})
        d["successes"] += c["successes"]
        d["trials"] += c["trials"]
    for cats in table.values():
        for d in cats.values():
            d["success"] = d["successes"] / d["trials"] if d["trials"] else float("nan")
        vals = [d["success"] for d in cats.values()]
        cats["average"] = {"success": sum(vals) / len(vals), "trials": sum(d["trials"] for d in cats.values())}
    return table


def category_markdown(table: dict[str, dict[str, dict]]) -> str:
    cats = sorted({c for row in table.values() for c in row if c != "average"})
    lines = ["| policy | " + " | ".join(cats) + " | average |", "|---" * (len(cats) + 2) + "|"]
    for policy, row in table.items():
        cells = [f"{row[c]['success']:.2f} ({row[c]['successes']}/{row[c]['trials']})" if c in row else "–" for c in cats]
        lines.append(f"| {policy} | " + " | ".join(cells) + f" | {row['average']['success']:.2f} |")
    return "\n".join(lines) + "\n"


def task_markdown(cells: list[dict]) -> str:
    """Task x policy: success (successes/trials) pooled over training seeds, and how many trials reached
    the memory-dependent decision (manipulation failures before it are not memory failures)."""
    policies = list(dict.fromkeys(c["policy"] for c in cells))
    tasks = list(dict.fromkeys(c["task"] for c in cells))
    lines = ["| task | " + " | ".join(policies) + " |", "|---" * (len(policies) + 1) + "|"]
    for task in tasks:
        row = []
        for policy in policies:
            mine = [c for c in cells if c["task"] == task and c["policy"] == policy]
            if not mine:
                row.append("–")
                continue
            k, n = sum(c["successes"] for c in mine), sum(c["trials"] for c in mine)
            reached = [c.get("reached_decision") for c in mine]
            tail = f", reached decision {sum(reached)}/{n}" if None not in reached else ""
            row.append(f"{k / n:.2f} ({k}/{n}{tail})")
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def pooled_milestones(cells: list[dict]) -> list[dict]:
    """One row per (policy, task): milestone counts and trials summed over training seeds."""
    pooled: dict[tuple[str, str], dict] = {}
    for c in cells:
        row = pooled.setdefault((c["policy"], c["task"]), {"policy": c["policy"], "task": c["task"], "trials": 0,
                                                            "milestones": {}})
        row["trials"] += c["trials"]
        for name, k in (c.get("milestones") or {}).items():
            row["milestones"][name] = row["milestones"].get(name, 0) + k
    return list(pooled.values())


def grid_tables(cells: list[dict]) -> tuple[dict, str]:
    """The category table and the markdown of a grid's cells (categories, tasks, milestones)."""
    table = category_rows(cells)
    return table, category_markdown(table) + "\n" + task_markdown(cells) + "\n" + milestone_table(pooled_milestones(cells))


def check_multitask(multitask: bool, tasks: list[str], overrides, parallel_tasks: bool | None = None) -> None:
    """--multitask trains on every task's file through data.extra_paths, which the grid sets itself."""
    if not multitask:
        return
    if len(tasks) < 2:
        raise ValueError("--multitask trains one policy on several tasks: give two or more --tasks")
    twice = sorted({t for t in tasks if tasks.count(t) > 1})
    if twice:
        raise ValueError(f"--multitask: {', '.join(twice)} given twice in --tasks; give each task once")
    if parallel_tasks is False:
        raise ValueError("--multitask trains on every task's demonstrations at once, so it collects them all "
                         "first: drop --task-by-task")
    if _overrides_of(overrides, "data.extra_paths"):
        raise ValueError("--multitask sets data.extra_paths to the other tasks' demonstration files itself; "
                         "drop the data.extra_paths override")


def multitask_heading(tasks: list[str]) -> str:
    """The line above a multi-task grid's tables."""
    return (f"One policy per policy and training seed, trained on all {len(tasks)} tasks together "
            f"(--multitask: {', '.join(tasks)}), evaluated on each.\n\n")


def trains_tasks_together(n_tasks: int, runs_per_task: int, train_processes: int) -> bool:
    """The grid's default order: train the runs of all tasks in one pool when task by task would leave
    training processes idle (fewer runs per task than processes), else one task after another."""
    return n_tasks > 1 and runs_per_task < train_processes


def run_grid(tasks: list[str], policies: list[str], seeds: list[int], out: Path, *, episodes: int, trials: int,
             eval_seeds: tuple[int, ...], variant: str = "lite", workers: int = 2, num_envs: int = 2,
             recipe: str = "quickstart.yaml", overrides: list[str] = (), encoder_id: str | None = None,
             train_processes: int = 2, perturb: float = 0.0, temporal_ensemble: float | None = None,
             data_from: Path | None = None, checkpoint: str = "final", parallel_tasks: bool | None = None,
             camera_size: int = DEFAULT_CAMERA_SIZE,
             select_on: tuple[int, ...] = (), ensemble: str | None = None, batched_inference: bool = False,
             multitask: bool = False) -> dict:
    from .grid_merge import declared_training
    from .pipeline import (check_tasks, check_training, data_dir_for, evaluate_policy, needs_object_coords,
                           prepare_data, run_config_for, train_in_parallel)
    from .seed_ensembles import check_ensemble_choice
    from .seed_selection import check_selection, select_training_seeds, selection_markdown

    check_tasks(tasks)
    checked = check_training(policies, recipe, overrides, encoder_id)[0]
    encoder_id = checked.data.encoder_id  # the recipe's unless --encoder; None: the policy encodes pixels
    check_checkpoint_choice(checkpoint, checked)
    check_selection(select_on, eval_seeds, seeds)
    check_ensemble_choice(ensemble, seeds)
    check_multitask(multitask, tasks, overrides, parallel_tasks)
    training = declared_training(checked)
    if multitask:  # every task's demonstrations are collected before the one run per policy and seed
        print(f"grid: --multitask: one run per policy and training seed on all {len(tasks)} tasks' demonstrations, "
              "evaluated on each task")
    elif parallel_tasks is None:
        parallel_tasks = trains_tasks_together(len(tasks), len(policies) * len(seeds), train_processes)
        if parallel_tasks:
            print(f"grid: {len(policies) * len(seeds)} run(s) per task and {train_processes} training processes: "
                  "collecting every task first, then training runs of all tasks at once (--task-by-task: not)")
    # one dataset per task for every policy; with object coordinates if any policy reads them
    coords = needs_object_coords(policies)
    data_dir = data_dir_for(out, data_from, tasks, variant, object_coords=coords, perturb=perturb,
                            camera_size=camera_size)
    Path(out).mkdir(parents=True, exist_ok=True)  # only once the inputs are checked

    def runs_of(task: str) -> list[tuple[str, str, int, str]]:
        return [(task, policy, seed, f"{task}-{variant}-{policy}-seed{seed}") for policy in policies for seed in seeds]

    def train_runs(runs: list, datasets: dict[str, Path]) -> list[tuple[Path, float]]:
        return train_in_parallel([run_config_for(policy, datasets[task], out / "runs", name, recipe=recipe,
                                                 overrides=list(overrides), encoder_id=encoder_id, seed=seed)
                                  for task, policy, seed, name in runs], processes=train_processes)

    def train_multitask(datasets: dict[str, Path]) -> tuple[list, list[tuple[Path, float]]]:
        """One run per policy and seed on every task's file (data.path the first, data.extra_paths the
        rest), and one cell per task of each run."""
        files = [datasets[task] for task in tasks]
        extra = [f"data.extra_paths={json.dumps([str(f) for f in files[1:]])}"]
        runs = [(policy, seed, f"multitask-{variant}-{policy}-seed{seed}") for policy in policies for seed in seeds]
        trained = train_in_parallel([run_config_for(policy, files[0], out / "runs", name, recipe=recipe,
                                                    overrides=[*extra, *overrides], encoder_id=encoder_id, seed=seed)
                                     for policy, seed, name in runs], processes=train_processes)
        return ([(task, *run) for task in tasks for run in runs], [done for _ in tasks for done in trained])

    def eval_dir(name: str, task: str, validation: bool) -> Path:
        folder = out / "runs" / name / _eval_folder(temporal_ensemble, checkpoint, validation, batched_inference)
        return folder / task if multitask else folder  # a multi-task run is evaluated on each of its tasks

    def collect(task: str) -> Path:
        return prepare_data(task, variant, episodes, data_dir, workers=workers, encoder_id=encoder_id,
                            object_coords=coords, perturb=perturb, camera_size=camera_size)

    def trained_batches():
        """(runs, their trained (policy_dir, seconds)): task by task, each task's results coming in as
        it finishes; or with parallel_tasks every task's runs in one batch after all the collection,
        so train_processes fill up even with one policy and one seed per task."""
        if multitask:
            yield train_multitask({task: collect(task) for task in tasks})
            return
        if parallel_tasks:
            datasets = {task: collect(task) for task in tasks}
            every = [run for task in tasks for run in runs_of(task)]
            yield every, train_runs(every, datasets)
            return
        for task in tasks:
            runs = runs_of(task)
            yield runs, train_runs(runs, {task: collect(task)})

    cells = []
    for runs, trained in trained_batches():
        for (task, policy, seed, name), (final_dir, seconds_train) in zip(runs, trained):
            policy_dir, extra = _selected_policy(final_dir, checkpoint)
            folder = eval_dir(name, task, validation=False)
            result, seconds_eval = evaluate_policy(policy, task, variant, policy_dir, folder,
                                                   trials=trials, eval_seeds=eval_seeds, num_envs=num_envs, videos=1,
                                                   temporal_ensemble=temporal_ensemble,
                                                   batched_inference=batched_inference)
            if select_on:  # the same trials on the validation seeds, for choosing among training seeds
                val, _ = evaluate_policy(policy, task, variant, policy_dir, eval_dir(name, task, validation=True),
                                         trials=trials, eval_seeds=tuple(select_on), num_envs=num_envs, videos=0,
                                         temporal_ensemble=temporal_ensemble, batched_inference=batched_inference)
                extra["validation"] = {"seeds": list(select_on), "success": val["success"],
                                          "successes": val["successes"], "trials": val["trials"],
                                          "reached_decision": val.get("reached_decision"),
                                          "memory_failures": val.get("memory_failures")}
            cells.append(_cell_row(policy, task, policy_dir, result, seed, seconds_train, seconds_eval, extra))
            print(f"{name}: success {result['success']:.2f} ({result['successes']}/{result['trials']})"
                  + (f", validation {extra['validation']['success']:.2f}" if select_on else ""))
            write_json(out / "results.json", {"cells": cells})
    table, md = grid_tables(cells)
    if multitask:  # the cells' policies are not one per task: the table says so before anything else
        md = multitask_heading(tasks) + md
    selection = select_training_seeds(cells) if select_on else []
    if selection:
        md += "\nTraining seed chosen on validation seeds " + ", ".join(map(str, select_on)) + \
              ", reported on test seeds " + ", ".join(map(str, eval_seeds)) + ":\n\n" + selection_markdown(selection)
    ensembles = evaluate_seed_ensembles(cells, out, ensemble, variant=variant, trials=trials, eval_seeds=eval_seeds,
                                        select_on=select_on, num_envs=num_envs, temporal_ensemble=temporal_ensemble,
                                        checkpoint=checkpoint, batched_inference=batched_inference,
                                        multitask=multitask) if ensemble else []
    if ensembles:
        from .seed_ensembles import ensemble_markdown

        md += f"\nThe training seeds' policies acting as one ({ensemble} of their chunks):\n\n" + \
              ensemble_markdown(ensembles)
    (out / "table.md").write_text(md)
    data = {"cells": cells, "categories": table, "markdown": md, "tasks": tasks, "policies": policies,
            "train_seeds": seeds, "eval_seeds": list(eval_seeds), "episodes": episodes, "trials": trials,
            "variant": variant, "recipe": recipe, "overrides": list(overrides), "training": training,
            "collect_perturb": perturb,
            "encoder_id": encoder_id, "camera_size": camera_size, "temporal_ensemble": temporal_ensemble,
            "checkpoint": checkpoint, "inference": "batched" if batched_inference else "alone",
            "select_on": list(select_on), "selection": selection, "ensemble": ensemble, "ensembles": ensembles,
            "multitask": multitask, "data_dir": str(data_dir)}
    write_json(out / "results.json", data)
    print(md)
    return data


def evaluate_seed_ensembles(cells: list[dict], out: Path, reduce: str, *, variant: str, trials: int,
                            eval_seeds: tuple[int, ...], select_on: tuple[int, ...] = (), num_envs: int = 2,
                            temporal_ensemble: float | None = None, checkpoint: str = "final",
                            per: str | None = None, videos: int = 1, batched_inference: bool = False,
                            multitask: bool = False) -> list[dict]:
    """Per task and policy (and per value of a scaling study's cell field ``per``: "n" or "demos") with
    two or more training seeds: their policies evaluated as one ensemble on the test seeds (and the
    validation seeds where given), each evaluation resumable."""
    from .pipeline import evaluate_policy
    from .seed_ensembles import ensemble_folder, ensemble_groups, ensemble_row

    # e.g. "-bestval", as the runs' folders
    execution = _eval_folder(temporal_ensemble, checkpoint, False, batched_inference)[len("eval"):]
    execution += "-multitask" if multitask else ""  # other policies than one per task, in folders of their own
    rows = []
    for key, mine in ensemble_groups(cells, ("task", "policy", per) if per else ("task", "policy")).items():
        task, policy = key[:2]
        label = f"{policy}-{per}{key[2]}" if per else policy  # the folder and file names
        dirs, seeds = [Path(c["checkpoint"]) for c in mine], [c["seed"] for c in mine]
        name = f"{label}-ensemble{len(mine)}"
        kw = dict(trials=trials, num_envs=num_envs, temporal_ensemble=temporal_ensemble, ensemble_reduce=reduce,
                  batched_inference=batched_inference)
        folder = ensemble_folder(out, task, variant, label, seeds, reduce, execution=execution)
        result, _ = evaluate_policy(name, task, variant, dirs, folder, eval_seeds=eval_seeds, videos=videos, **kw)
        validation = None
        if select_on:
            validation, _ = evaluate_policy(name, task, variant, dirs,
                                            ensemble_folder(out, task, variant, label, seeds, reduce, True, execution),
                                            eval_seeds=tuple(select_on), videos=0, **kw)
            validation = {**validation, "seeds": list(select_on)}
        row = ensemble_row(task, policy, mine, reduce, result, validation)
        rows.append({**row, per: key[2]} if per else row)
        print(f"{task} {name} (seeds {seeds}): success {result['success']:.2f} ({result['successes']}/{result['trials']})")
    return rows


SWEEPS = {"n": "model.memory_steps", "demos": "data.max_demos"}  # a scaling study's cell field -> override


def _overrides_of(overrides, key: str) -> list[str]:
    """The ``key=value`` overrides that set ``key``."""
    return [o for o in overrides if o.split("=", 1)[0] == key]


def run_scaling(task: str, memory: list[int], out: Path, **kw) -> dict:
    """Success against memory n: one run per budget n (``model.memory_steps=n``), on the same windows."""
    return _run_sweep(task, "n", memory, out, **kw)


def run_demo_scaling(task: str, demos: list[int], out: Path, *, episodes: int | None = None,
                     steps_per_demo: int | None = None, **kw) -> dict:
    """Success against the number of demonstrations: one collection of ``episodes`` (default: the
    largest count), and one run per count N on its first N demonstrations (``data.max_demos=N``),
    so every smaller training set is a subset of the larger ones. ``steps_per_demo=K`` trains each
    count for K * N steps, the same passes over the data for every count (a fixed ``train.max_steps``
    under-trains the larger sets)."""
    episodes = max(demos) if episodes is None else episodes
    if episodes < max(demos):
        raise ValueError(f"--episodes {episodes} is fewer than the largest --demos {max(demos)}: collect at least "
                         f"{max(demos)} (leave --episodes out to collect exactly that many)")
    per_cell = {}
    if steps_per_demo is not None:
        if steps_per_demo < 1:
            raise ValueError(f"--steps-per-demo must be a positive number of training steps, got {steps_per_demo}")
        fixed = _overrides_of(kw.get("overrides", ()), "train.max_steps")
        if fixed:
            raise ValueError(f"{fixed[0]}: --steps-per-demo sets each count's train.max_steps (K * N); "
                             "drop one of the two")
        per_cell = {n: [f"train.max_steps={steps_per_demo * n}"] for n in demos}
    return _run_sweep(task, "demos", demos, out, episodes=episodes, cell_overrides=per_cell,
                      extra_results={"steps_per_demo": steps_per_demo}, **kw)


def _run_sweep(task: str, sweep: str, values: list[int], out: Path, *, policy: str = "prism",
               seeds: list[int] = (0,), episodes: int, trials: int, eval_seeds: tuple[int, ...],
               variant: str = "lite", workers: int = 2, num_envs: int = 2, recipe: str = "quickstart.yaml",
               overrides: list[str] = (), encoder_id: str | None = None, train_processes: int = 2,
               perturb: float = 0.0, temporal_ensemble: float | None = None, data_from: Path | None = None,
               checkpoint: str = "final", ensemble: str | None = None,
               camera_size: int = DEFAULT_CAMERA_SIZE, cell_overrides: dict[int, list[str]] | None = None,
               extra_results: dict | None = None, batched_inference: bool = False) -> dict:
    from .pipeline import (check_tasks, check_training, data_dir_for, evaluate_policy, needs_object_coords,
                           prepare_data, run_config_for, train_in_parallel)
    from .seed_ensembles import check_ensemble_choice

    check_tasks([task])
    if not values or min(values) < 1:
        raise ValueError(f"a scaling study needs positive values to sweep, got {values}")
    field = SWEEPS[sweep]
    swept = _overrides_of(overrides, field)
    if swept:
        raise ValueError(f"{swept[0]}: the study sets {field} itself for each cell; drop the override")
    check_ensemble_choice(ensemble, seeds)
    per_cell = {v: [f"{field}={v}", *(cell_overrides or {}).get(v, [])] for v in values}  # each cell's overrides
    checked = check_training([policy], recipe, overrides, encoder_id)[0]
    encoder_id = checked.data.encoder_id
    check_checkpoint_choice(checkpoint, checked)
    window = checked.data.memory_steps
    if sweep == "n" and window is not None and max(values) > window:
        raise ValueError(f"memory n={max(values)} exceeds the training windows (data.memory_steps={window}): "
                         f"such a budget would never see more than {window} steps; add the override "
                         f"data.memory_steps={max(values)} so every cell trains on the same, long enough windows")
    for v in values:  # every cell's config is valid before anything is collected
        check_training([policy], recipe, [*overrides, *per_cell[v]], encoder_id)
    coords = needs_object_coords([policy])
    data_dir = data_dir_for(out, data_from, [task], variant, object_coords=coords, perturb=perturb,
                            camera_size=camera_size)
    Path(out).mkdir(parents=True, exist_ok=True)  # only once the inputs are checked
    dataset = prepare_data(task, variant, episodes, data_dir, workers=workers, encoder_id=encoder_id,
                           object_coords=coords, perturb=perturb, camera_size=camera_size)
    runs = [(v, seed, f"{task}-{variant}-{policy}-{sweep}{v}-seed{seed}") for v in values for seed in seeds]
    configs = [run_config_for(policy, dataset, out / "runs", name, recipe=recipe, seed=seed,
                              overrides=[*overrides, *per_cell[v]], encoder_id=encoder_id)
               for v, seed, name in runs]
    trained = train_in_parallel(configs, processes=train_processes)
    cells = []
    for (v, seed, name), config, (final_dir, seconds_train) in zip(runs, configs, trained):
        policy_dir, extra = _selected_policy(final_dir, checkpoint)
        result, seconds_eval = evaluate_policy(policy, task, variant, policy_dir,
                                               out / "runs" / name / _eval_folder(temporal_ensemble, checkpoint, False,
                                                                                  batched_inference),
                                               trials=trials, eval_seeds=eval_seeds, num_envs=num_envs, videos=0,
                                               temporal_ensemble=temporal_ensemble, batched_inference=batched_inference)
        cells.append(_cell_row(policy, task, policy_dir, result, seed, seconds_train, seconds_eval,
                               {sweep: v, "train_steps": config.train.max_steps, **extra}))
        print(f"{sweep}={v} seed={seed}: success {result['success']:.2f} ({result['successes']}/{result['trials']})")
        write_json(out / "results.json", {"cells": cells})
    ensembles = evaluate_seed_ensembles(cells, out, ensemble, variant=variant, trials=trials, eval_seeds=eval_seeds,
                                        num_envs=num_envs, temporal_ensemble=temporal_ensemble,
                                        checkpoint=checkpoint, per=sweep, videos=0,
                                        batched_inference=batched_inference) if ensemble else []
    data = {"task": task, "variant": variant, "policy": policy, "sweep": sweep, "cells": cells,
            ("memory_steps" if sweep == "n" else "demos"): list(values),
            "train_seeds": list(seeds), "eval_seeds": list(eval_seeds), "episodes": episodes, "trials": trials,
            "collect_perturb": perturb, "encoder_id": encoder_id, "camera_size": camera_size,
            "temporal_ensemble": temporal_ensemble, "checkpoint": checkpoint,
            "inference": "batched" if batched_inference else "alone", "ensemble": ensemble, "ensembles": ensembles,
            "data_dir": str(data_dir), **(extra_results or {})}
    md = scaling_markdown(cells, checked.data.memory_stride, sweep)
    if ensembles:
        md += f"\nThe training seeds' policies acting as one ({ensemble} of their chunks):\n\n" + \
              scaling_ensemble_markdown(ensembles, sweep)
    data["markdown"] = md
    (out / "table.md").write_text(md)
    print(md)
    write_json(out / "results.json", data)
    plot_scaling(cells, out / "scaling.png", f"{policy} on {task}-{variant}", ensembles, sweep)
    return data


def scaling_markdown(cells: list[dict], memory_stride: int, sweep: str = "n") -> str:
    """Success per memory budget n (or per number of demonstrations, ``sweep="demos"``), pooled over
    training seeds (each seed's too where several), with the history n spans, how many trials reached
    the decision, and where they stopped."""
    from remembench.tasks.base import CONTROL_FREQ

    first = "| memory n | history |" if sweep == "n" else "| demonstrations | training steps |"
    lines = [first + " success | reached the decision | trials reaching each milestone |",
             "|---|---|---|---|---|"]
    for v in sorted({c[sweep] for c in cells}):
        mine = [c for c in cells if c[sweep] == v]
        trials, successes = sum(c["trials"] for c in mine), sum(c["successes"] for c in mine)
        success = f"{successes / max(trials, 1):.2f} ({successes}/{trials})"
        if len(mine) > 1:
            success += "; seeds " + ", ".join(f"{c['seed']}: {c['success']:.2f}" for c in mine)
        reached = [c.get("reached_decision") for c in mine]
        reached = f"{sum(reached)}/{trials}" if None not in reached else "–"
        milestones = pooled_milestones(mine)[0]["milestones"]  # one policy and task in a scaling study
        steps = v * memory_stride
        if sweep == "n":
            head = f"| {v} | {steps} control steps ({steps / CONTROL_FREQ:.1f} s) |"
        else:  # every seed of a count trains as long; older results.json files lack train_steps
            head = f"| {v} | {mine[0].get('train_steps', '?')} |"
        lines.append(f"{head} {success} | {reached} | "
                     + (", ".join(f"{name} {k}" for name, k in milestones.items()) or "–") + " |")
    return "\n".join(lines) + "\n"


def scaling_ensemble_markdown(rows: list[dict], sweep: str = "n") -> str:
    first = "memory n" if sweep == "n" else "demonstrations"
    lines = [f"| {first} | ensemble of the seeds | mean seed | best seed (picked on test) |", "|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: r[sweep]):
        lines.append(f"| {r[sweep]} | {r['success']:.2f} ({r['successes']}/{r['trials']}) | "
                     f"{r['mean_member_success']:.2f} | {r['best_member_success']:.2f} |")
    return "\n".join(lines) + "\n"


def plot_scaling(cells: list[dict], path: Path, title: str, ensembles: list[dict] = (), sweep: str = "n") -> None:
    """Mean success over training seeds per n (or number of demonstrations; bars: their spread), and
    the seeds' ensemble where run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = sorted({c[sweep] for c in cells})
    means, errs = [], []
    for x in xs:
        s = [c["success"] for c in cells if c[sweep] == x]
        m = sum(s) / len(s)
        means.append(m)
        errs.append(math.sqrt(sum((y - m) ** 2 for y in s) / len(s)) if len(s) > 1 else 0.0)
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.errorbar(xs, means, yerr=errs, marker="o", capsize=3,
                label=f"one seed (mean of {len(cells) // len(xs)})" if ensembles else None)
    if ensembles:
        rows = sorted(ensembles, key=lambda r: r[sweep])
        ax.plot([r[sweep] for r in rows], [r["success"] for r in rows], marker="s", linestyle="--",
                label=f"the seeds as one ({rows[0]['reduce']})")
        ax.legend(fontsize=8)
    ax.set_xscale("log", base=2)
    if sweep == "demos":  # counts like 25, 50, 150 read better as themselves than as powers of two
        ax.set_xticks(xs, [str(x) for x in xs])
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("memory n (memory steps)" if sweep == "n" else "demonstrations trained on")
    ax.set_ylabel("closed-loop success")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .evaluate import add_environment_arguments

    sub = p.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds")
    common.add_argument("--eval-seeds", type=int, nargs="+", default=[0], help="evaluation seeds")
    common.add_argument("--episodes", type=int, default=50,
                        help="demonstrations to collect per task (default 50; demos: the largest --demos)")
    common.add_argument("--trials", type=int, default=20, help="closed-loop trials per eval seed")
    common.add_argument("--variant", default="lite", choices=["lite", "full"])
    common.add_argument("--workers", type=int, default=2)
    add_environment_arguments(common)
    common.add_argument("--train-processes", type=int, default=2,
                        help="runs trained at once, one process and one torch thread each (1: in turn)")
    common.add_argument("--recipe", default="quickstart.yaml",
                        help="training config: a YAML file or a name in configs/, e.g. lite, lite_switches "
                             "(default: quickstart)")
    common.add_argument("--encoder", help="frozen encoder id for the feature cache (default: the recipe's "
                                          "data.encoder_id: patch4 in the shipped feature recipes, none in "
                                          "lite_switches_cnn, whose policy encodes pixels itself)")
    common.add_argument("--camera-size", type=int, default=DEFAULT_CAMERA_SIZE,
                        help="square camera image side of the demonstrations (its own data file when not "
                             f"{DEFAULT_CAMERA_SIZE}); the evaluation renders at the same size")
    common.add_argument("--perturb", type=float, default=0.0,
                        help="collect the demonstrations with DART-style execution noise of this std "
                             "(remembench collect --perturb; its own data file)")
    common.add_argument("--temporal-ensemble", type=float, metavar="M",
                        help="evaluate with ACT-style temporal ensembling of overlapping chunks (prism eval "
                             "--temporal-ensemble); default off")
    common.add_argument("--checkpoint", choices=CHECKPOINTS, default="final",
                        help="which policy of each run to evaluate: the last step's (final, default) or the one "
                             "with the lowest validation loss (best-val; needs data.val_demos=K among the overrides)")
    common.add_argument("--out", type=Path, required=True)
    common.add_argument("--data-from", type=Path, metavar="DIR",
                        help="reuse the demonstrations (and feature caches) in DIR, e.g. another experiment's "
                             "OUT/data, instead of collecting into OUT/data; each task's file must be there "
                             "(the same name, so the same variant and --perturb), its settings are checked, "
                             "and a partial file is completed in place; experiments running at once may share a "
                             "folder whose files are finished")
    common.add_argument("overrides", nargs="*", help="training overrides for every cell, e.g. train.max_steps=300")
    g = sub.add_parser("grid", parents=[common], help="tasks x policies x seeds, category table")
    g.add_argument("--tasks", nargs="+", required=True)
    g.add_argument("--policies", nargs="+", default=["prism", "prism-nomem"])
    g.add_argument("--select-on", type=int, nargs="+", default=[], metavar="SEED",
                   help="validation evaluation seeds: evaluate every run on them too, choose per task and policy "
                        "the training seed that did best there, and report its success on --eval-seeds (which "
                        "must not overlap) beside the mean over seeds (needs two or more --seeds)")
    g.add_argument("--ensemble", choices=["mean", "median"],
                   help="also evaluate, per task and policy, the policies of all training seeds acting as one "
                        "(prism eval A B C --ensemble; their chunks combined by this statistic) on --eval-seeds and "
                        "any --select-on seeds, reported beside the mean and best seed (needs two or more --seeds)")
    order = g.add_mutually_exclusive_group()
    order.add_argument("--parallel-tasks", action="store_true", default=None,
                       help="collect every task's demonstrations first, then train the runs of all tasks "
                            "--train-processes at a time (default when a task has fewer runs than "
                            "--train-processes, e.g. one policy and one seed)")
    order.add_argument("--task-by-task", dest="parallel_tasks", action="store_false",
                       help="collect, train and evaluate one task after another, each task's results as soon as "
                            "it is done (default when a task has at least --train-processes runs)")
    g.add_argument("--multitask", action="store_true",
                   help="one run per policy and training seed on all --tasks' demonstrations together "
                        "(data.extra_paths; each demo's instruction names its task) and evaluate it on each task, "
                        "instead of one policy per task; give train.max_steps=<sum of the single-task runs' steps> "
                        "for as many passes per task")
    s = sub.add_parser("scaling", parents=[common], help="success vs memory n for one task")
    s.add_argument("--task", required=True)
    s.add_argument("--policy", default="prism")
    s.add_argument("--n", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32])
    s.add_argument("--ensemble", choices=["mean", "median"],
                   help="also evaluate, per memory n, the policies of all training seeds acting as one "
                        "(prism eval A B C --ensemble) on --eval-seeds; a second curve in the plot (needs two or "
                        "more --seeds)")
    d = sub.add_parser("demos", parents=[common], help="success vs the number of demonstrations for one task")
    d.add_argument("--task", required=True)
    d.add_argument("--policy", default="prism")
    d.add_argument("--demos", type=int, nargs="+", required=True, metavar="N",
                   help="demonstration counts; each run trains on the first N of one collection (data.max_demos=N)")
    d.add_argument("--ensemble", choices=["mean", "median"],
                   help="also evaluate, per count, the policies of all training seeds acting as one")
    d.add_argument("--steps-per-demo", type=int, metavar="K",
                   help="train each count N for K*N steps (train.max_steps), the same passes over the data for "
                        "every count; default: the recipe's fixed train.max_steps for all counts, which under-trains "
                        "the larger sets (the lite recipe is 2000 steps on 50 demonstrations: K=40)")
    d.set_defaults(episodes=None)  # collect the largest --demos unless told more (a --data-from file may hold more)
    m = sub.add_parser("merge", help="one table from several grids' results.json (a study split across machines)")
    m.add_argument("results", nargs="+", type=Path, help="results.json files written by prism experiment grid")
    m.add_argument("--out", type=Path, required=True, help="folder for the merged results.json and table.md")
    m.add_argument("--policies", nargs="+", help="keep only these policies' cells (default: all)")


def run(args: argparse.Namespace) -> int:
    if args.experiment == "merge":
        from .grid_merge import merge_grids

        merge_grids(args.results, args.out, policies=args.policies)
        print(f"wrote {args.out / 'results.json'}")
        return 0
    from .pipeline import recipe_name

    common = dict(episodes=args.episodes, trials=args.trials, eval_seeds=tuple(args.eval_seeds), variant=args.variant,
                  workers=args.workers, num_envs=args.num_envs, recipe=recipe_name(args.recipe),
                  overrides=args.overrides,
                  encoder_id=args.encoder, train_processes=args.train_processes, perturb=args.perturb,
                  temporal_ensemble=args.temporal_ensemble, data_from=args.data_from, checkpoint=args.checkpoint,
                  camera_size=args.camera_size, batched_inference=args.batched_inference)
    if args.experiment == "grid":
        run_grid(args.tasks, args.policies, args.seeds, args.out, parallel_tasks=args.parallel_tasks,
                 select_on=tuple(args.select_on), ensemble=args.ensemble, multitask=args.multitask, **common)
    elif args.experiment == "demos":
        run_demo_scaling(args.task, args.demos, args.out, policy=args.policy, seeds=args.seeds,
                         ensemble=args.ensemble, steps_per_demo=args.steps_per_demo, **common)
    else:
        run_scaling(args.task, args.n, args.out, policy=args.policy, seeds=args.seeds, ensemble=args.ensemble,
                    **common)
    print(f"wrote {args.out / 'results.json'}")
    return 0
