"""The stages every end-to-end job shares: demonstrations -> feature cache -> train -> evaluate.

Used by ``prism quickstart`` and ``prism experiment`` so both run exactly the same path.
Every stage resumes: collection keeps finished episodes, the feature cache is reused while it
matches the dataset and encoder, training resumes from its last checkpoint, and an
evaluation whose result file exists (same checkpoint, task, trials and seeds) is not rerun, and
an interrupted one keeps the trials it finished.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

from .evaluation.runner import DEFAULT_CAMERA_SIZE


def configs_dir() -> Path:
    """The repository's configs/ folder (training recipes)."""
    return Path(__file__).resolve().parents[2] / "configs"


def needs_object_coords(policies) -> bool:
    """Whether any of these policies reads per-object pixel coordinates (then the data must have them)."""
    from .policies.registry import reads_object_coords

    return any(reads_object_coords(p) for p in policies)


def dataset_path(task: str, variant: str, out_dir: Path, *, object_coords: bool = False,
                 perturb: float = 0.0, camera_size: int = DEFAULT_CAMERA_SIZE) -> Path:
    """Where the pipeline keeps one task's demonstrations: settings that change the recording
    (object coordinates, execution noise, another camera size) get their own file, as a resumed
    collection must keep its settings."""
    suffix = ("-coords" if object_coords else "") + (f"-perturb{perturb:g}" if perturb > 0 else "")
    suffix += f"-px{camera_size}" if camera_size != DEFAULT_CAMERA_SIZE else ""
    return Path(out_dir) / f"{task}-{variant}{suffix}.hdf5"


def data_dir_for(out: Path, data_from: Path | None, tasks: list[str], variant: str, *, object_coords: bool = False,
                 perturb: float = 0.0, camera_size: int = DEFAULT_CAMERA_SIZE) -> Path:
    """``OUT/data``, or ``--data-from DIR`` (an earlier run's ``OUT/data``) once every task's file
    is found there: a mistyped folder must not start a fresh collection somewhere else."""
    if data_from is None:
        return Path(out) / "data"
    if not Path(data_from).is_dir():
        raise FileNotFoundError(f"--data-from {data_from}: no such folder; give an earlier run's OUT/data "
                                "folder, or drop --data-from to collect into OUT/data")
    files = [dataset_path(t, variant, data_from, object_coords=object_coords, perturb=perturb, camera_size=camera_size)
             for t in tasks]
    missing = [f.name for f in files if not f.exists()]
    if missing:
        found = sorted(p.name for p in Path(data_from).glob("*.hdf5")) or ["no .hdf5 files"]
        raise FileNotFoundError(f"--data-from {data_from} lacks {', '.join(missing)} (found: {', '.join(found)}); "
                                "the file name carries the variant, --perturb and --camera-size, so pass the same ones as the "
                                "run that collected it, or drop --data-from to collect into OUT/data")
    return Path(data_from)


def check_tasks(tasks) -> None:
    """Every task name is a ReMemBench task, checked before any work; a word that looks like a training
    override (``key=value``) was most likely swallowed by an option that takes several values."""
    import remembench

    known = remembench.available_tasks()
    unknown = [t for t in tasks if t not in known]
    if not unknown:
        return
    hint = ""
    if any("=" in t for t in unknown):
        hint = ("; a key=value word after --tasks or --task is read as a task: give the training overrides "
                "before the options, or after '--'")
    raise ValueError(f"unknown task(s) {', '.join(map(repr, unknown))}; available: {', '.join(known)}{hint}")


def prepare_data(task: str, variant: str, episodes: int, out_dir: Path, *, workers: int = 2, seed: int = 0,
                 encoder_id: str | None = "patch4", object_coords: bool = False, perturb: float = 0.0,
                 camera_size: int = DEFAULT_CAMERA_SIZE) -> Path:
    """Collect ``episodes`` expert demonstrations (resumable) and build their feature cache
    (none with ``encoder_id=None``: a policy that encodes pixels itself).
    ``object_coords``: also record the objects' agent-view pixel coordinates (for sam2act);
    ``perturb``: DART-style execution noise (``remembench collect --perturb``);
    ``camera_size``: the square camera image side."""
    from remembench.collect import collect

    from .data.features import open_feature_cache

    dataset = dataset_path(task, variant, out_dir, object_coords=object_coords, perturb=perturb,
                           camera_size=camera_size)
    collect(task, episodes, dataset, workers=workers, seed=seed, variant=variant, object_coords=object_coords,
            perturb=perturb, camera_size=camera_size)
    if encoder_id is not None:
        open_feature_cache(dataset, encoder_id, rebuild=True).close()  # reused while it matches
    return dataset


def recipe_path(recipe: str | Path) -> Path:
    """A training recipe: a YAML file, or a name in configs/ with or without ``.yaml`` ("lite")."""
    given = Path(recipe)
    for candidate in (given, configs_dir() / given, configs_dir() / f"{given}.yaml"):
        if candidate.is_file():
            return candidate
    names = sorted(p.stem for p in configs_dir().glob("*.yaml"))
    known = f" ({', '.join(names)})" if names else " (none here: run from a clone of the repository)"
    raise FileNotFoundError(f"training recipe {str(recipe)!r} not found: give a YAML file or one of configs/{known}")


def recipe_name(recipe: str | Path) -> str:
    """How a run records its recipe: the file name for one in configs/ ("lite" -> "lite.yaml"), else the path."""
    path = recipe_path(recipe)
    return path.name if path.resolve().parent == configs_dir() else str(path)


def check_training(policies, recipe: str, overrides: list[str] = (), encoder_id: str | None = None) -> list:
    """Load the recipe with the overrides for every policy before any data is collected, so that a mistyped
    recipe, field or policy fails in seconds with the config's own message, not after the collection.
    Returns the configs (with a placeholder data path); ``encoder_id`` None keeps the recipe's."""
    from .train import check_visual_inputs

    configs = [run_config_for(policy, Path("check.hdf5"), Path("runs"), "check", recipe=recipe, overrides=overrides,
                              encoder_id=encoder_id) for policy in policies]
    for cfg in configs:  # the data will be features exactly when an encoder id is set
        vision = cfg.model.policy_config().vision_encoder  # the registered policy's, unless overridden
        check_visual_inputs(cfg.data.encoder_id is not None, vision, cfg.model.policy, cfg.data.encoder_id)
    return configs


def run_config_for(policy: str, dataset: Path, runs_dir: Path, run_name: str, *, recipe: str = "quickstart.yaml",
                   overrides: list[str] = (), encoder_id: str | None = None, seed: int = 0):
    """The RunConfig of one pipeline training run: the recipe file plus the pipeline's overrides
    (``encoder_id`` None: the recipe's ``data.encoder_id``)."""
    from .run_config import RunConfig

    all_overrides = [f"name={run_name}", f"output_dir={runs_dir}", f"seed={seed}", f"model.policy={policy}",
                     f"data.path={dataset}", *([f"data.encoder_id={encoder_id}"] if encoder_id is not None else []), *overrides]
    # prism-nomem keeps its registered n=1 on the same windows (run_config's memory-budget rule)
    return RunConfig.load(recipe_path(recipe), all_overrides)


_ORPHANED = threading.Event()


def _stop_when_orphaned(parent_pid: int) -> None:
    """A training child whose parent was killed (``kill``, not Ctrl-C, which reaches the whole
    process group) must not train on unseen: stop it like a pre-emption, so it checkpoints the
    step it reached and exits, and a rerun resumes from there."""
    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        _ORPHANED.set()
        os.kill(os.getpid(), signal.SIGTERM)  # the trainer saves at the end of its current step
        time.sleep(120.0)
        os._exit(143)  # the trainer never got to stop

    threading.Thread(target=watch, name="stop-when-orphaned", daemon=True).start()


def _train_in_child(run_config, parent_pid: int | None = None) -> tuple[str, float]:
    from .train import train

    if parent_pid is not None:
        _stop_when_orphaned(parent_pid)
    t0 = time.perf_counter()
    try:
        return str(train(run_config)), time.perf_counter() - t0
    finally:
        if _ORPHANED.is_set():
            os._exit(143)  # nobody reads the result, and the pool's pipes would keep this process waiting


def train_in_parallel(run_configs: list, processes: int = 2) -> list[tuple[Path, float]]:
    """Train several runs at once, each in its own process (spawned, so no torch state is forked),
    with one progress bar per run read from its metrics log. Returns (policy_dir, seconds) per
    run. Each run resumes from its own checkpoints, so an interrupted call loses no finished work.
    With ``processes=1`` the runs train one after the other in this process."""
    if processes <= 1 or len(run_configs) <= 1:
        return [(Path(d), s) for d, s in map(_train_in_child, run_configs)]

    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from tqdm.auto import tqdm

    children = [rc.with_overrides(["train.progress=false"]) for rc in run_configs]
    bars = [tqdm(total=rc.train.max_steps, desc=f"train {rc.name}", position=i, leave=True, unit="step")
            for i, rc in enumerate(children)]
    with ProcessPoolExecutor(max_workers=processes, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_train_in_child, rc, os.getpid()) for rc in children]
        while not all(f.done() for f in futures):
            time.sleep(2.0)
            for bar, rc in zip(bars, children):
                bar.n = _last_logged_step(Path(rc.output_dir) / rc.name / "metrics.jsonl")
                bar.refresh()
        results = [f.result() for f in futures]  # re-raises a child's error here
    for bar, rc in zip(bars, children):
        bar.n = rc.train.max_steps
        bar.close()
    return [(Path(d), s) for d, s in results]


def _last_logged_step(path: Path) -> int:
    try:
        with open(path, "rb") as f:
            lines = f.read().splitlines()
        return int(json.loads(lines[-1])["step"]) if lines else 0
    except (OSError, ValueError, KeyError, IndexError):
        return 0


_INFERENCE_WORDS = {"alone": "each alone through the policy", "batched": "through the policy as one batch"}


def _saved_settings(saved: dict) -> dict:
    """A saved evaluation's settings as written now: one saved before the evaluator recorded how it ran
    the environments (``inference``) ran them as one batch (the only way before 2026-12-21)."""
    return saved if "inference" in saved else {**saved, "inference": "batched"}


def _same_evaluation(saved: dict | None, settings: dict) -> bool:
    """Whether a saved evaluation's settings are these. One saved before weights were fingerprinted
    (no ``weights_sha256``) matches on the rest, so older grids resume without rerunning evaluations;
    one saved before ``inference`` was recorded matches a batched evaluation with any ``num_envs``
    (it was batched and did not record how many environments)."""
    if not isinstance(saved, dict):
        return False
    if "weights_sha256" not in saved:
        settings = {k: v for k, v in settings.items() if k != "weights_sha256"}
    if "inference" not in saved:
        settings = {k: v for k, v in settings.items() if k != "num_envs"}
    return _without_path(_saved_settings(saved)) == _without_path(settings)


def _without_path(settings: dict) -> dict:
    """Settings to compare: where the weights are fingerprinted the fingerprint says which policy it is, so
    the folder's path may be spelled another way (relative or absolute, a moved output folder)."""
    prints = settings.get("weights_sha256")
    prints = prints if isinstance(prints, list) else [prints]  # an ensemble's: one per member
    return {k: v for k, v in settings.items() if k != "checkpoint"} if all(prints) else settings


def _other_trials_only(saved: dict | None, settings: dict) -> bool:
    """Whether a saved evaluation ran the same policy (fingerprinted weights) the same way, each environment
    alone, on other evaluation seeds or trial counts only: then each trial it shares with this one (the same
    env seed) is the trial this one would run, and is reused. Batched trials depend on their batch-mates."""
    if not isinstance(saved, dict) or not saved.get("weights_sha256") or saved.get("inference") != "alone":
        return False
    rest = lambda d: {k: v for k, v in _without_path(d).items() if k not in ("trials", "eval_seeds")}  # noqa: E731
    return settings.get("inference") == "alone" and rest(saved) == rest(settings)


def evaluate_policy(policy: str, task: str, variant: str, policy_dir: Path | list[Path], eval_dir: Path, *,
                    trials: int = 20, eval_seeds: tuple[int, ...] = (0,), num_envs: int = 2, videos: int = 1,
                    temporal_ensemble: float | None = None, ensemble_reduce: str = "mean",
                    batched_inference: bool = False) -> tuple[dict, float]:
    """Closed-loop evaluation of a trained policy, or of several policy folders acting as one ensemble
    (their chunks combined by ``ensemble_reduce``); a finished evaluation with the same settings is
    read back instead of rerun, an interrupted one runs only its unfinished trials, and one on more
    seeds or trials than a finished one reuses that one's trials (each environment alone). Each environment
    runs through the policy alone unless ``batched_inference`` (then the outcome depends on
    ``num_envs``, which is recorded). Returns (RolloutResult.to_dict(), seconds)."""
    from .evaluate import Checkpoint, camera_size_for, evaluate_checkpoint, keep_earlier_report, write_report
    from .evaluation.journal import folder_fingerprint
    from .evaluation.runner import RolloutConfig

    ensemble = isinstance(policy_dir, (list, tuple))
    policy_dirs = list(policy_dir) if ensemble else [policy_dir]
    eval_dir = Path(eval_dir)
    result_file = eval_dir / "eval.json"
    settings = {"checkpoint": [str(p) for p in policy_dir] if ensemble else str(policy_dir), "task": task,
                "variant": variant, "trials": trials, "eval_seeds": list(eval_seeds)}
    if temporal_ensemble is not None:  # absent when off, so evaluations saved before the option still match
        settings["temporal_ensemble"] = temporal_ensemble
    if ensemble:
        settings["ensemble_reduce"] = ensemble_reduce
    settings["inference"] = "batched" if batched_inference else "alone"
    if batched_inference:  # a batch's size changes its float arithmetic, so the trials depend on it
        settings["num_envs"] = num_envs
    # the weights too: a policy retrained in place under the same path is another policy
    # (a missing folder: Checkpoint.load below says what is wrong)
    prints = [folder_fingerprint(p) if Path(p).is_dir() else None for p in policy_dirs]
    settings["weights_sha256"] = prints if ensemble else prints[0]
    t0 = time.perf_counter()
    reuse = None
    if result_file.exists():
        saved = json.loads(result_file.read_text())
        if _same_evaluation(saved.get("settings"), settings):
            return saved["tasks"][task], 0.0
        before = saved.get("settings")
        if _other_trials_only(before, settings):
            reuse = saved["tasks"][task]
            # trials this evaluation does not run: the earlier file is kept beside, not overwritten
            now = set(RolloutConfig(task=task, trials=trials, seeds=eval_seeds).trial_seeds())
            keep_earlier_report(result_file, {**saved, "eval_seeds": before["eval_seeds"], "trials": before["trials"]},
                                {task: now})
        ran = _saved_settings(before).get("inference") if isinstance(before, dict) else None
        if ran is not None and ran != settings["inference"]:
            # another evaluator's measurement of the same policy: kept beside, not overwritten
            kept = result_file.with_name(f"eval.{ran}.json")
            result_file.replace(kept)
            print(f"{result_file} ran the environments {_INFERENCE_WORDS[ran]}; "
                  f"this evaluation runs them {_INFERENCE_WORDS[settings['inference']]}, so it runs again "
                  f"(the earlier one is kept as {kept.name})")
    ckpts = [Checkpoint.load(p) for p in policy_dirs]
    for ckpt, p, fingerprint in zip(ckpts, policy_dirs, prints):
        if ckpt.path == Path(p):  # the folder fingerprinted above: the trial journal need not read it again
            ckpt.weights_sha256 = fingerprint
    camera_size = camera_size_for(ckpts)  # the size the training demonstrations had
    for ckpt in ckpts:
        ckpt.check_task(task)
        ckpt.check_layout(task, variant, camera_size)
    cfg = RolloutConfig(task=task, variant=variant, trials=trials, seeds=eval_seeds, num_envs=num_envs,
                        video_trials=videos)
    # several checkpoints are checked to fit together there
    journal = eval_dir / "trials.jsonl"  # an interrupted evaluation resumes from its finished trials
    rollout = evaluate_checkpoint(ckpts, cfg, temporal_ensemble=temporal_ensemble, ensemble_reduce=ensemble_reduce,
                                  journal=journal, batched_inference=batched_inference, reuse=reuse)
    label = ", ".join(settings["checkpoint"]) if ensemble else settings["checkpoint"]
    write_report([rollout], eval_dir, result_file, policy, label, ckpts[0].memory_stride, extra={"settings": settings})
    journal.unlink(missing_ok=True)
    return rollout.to_dict(), time.perf_counter() - t0
