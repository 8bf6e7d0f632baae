"""The stages every end-to-end job shares: demonstrations -> feature cache -> train -> evaluate.

Used by ``prism quickstart`` and ``prism experiment`` so both run exactly the same path.
Every stage resumes: collection keeps finished episodes, the feature cache is reused while it
matches the dataset and encoder, training resumes from its last checkpoint, and an
evaluation whose result file exists (same checkpoint, task, trials and seeds) is not rerun.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path


def configs_dir() -> Path:
    """The repository's configs/ folder (training recipes)."""
    return Path(__file__).resolve().parents[2] / "configs"


def prepare_data(task: str, variant: str, episodes: int, out_dir: Path, *, workers: int = 2, seed: int = 0,
                 encoder_id: str = "patch16") -> Path:
    """Collect ``episodes`` expert demonstrations (resumable) and build their feature cache."""
    from remembench.collect import collect

    from .data.features import open_feature_cache

    dataset = Path(out_dir) / f"{task}-{variant}.hdf5"
    collect(task, episodes, dataset, workers=workers, seed=seed, variant=variant)
    open_feature_cache(dataset, encoder_id, rebuild=True).close()  # reused while it matches
    return dataset


@dataclass
class TrainEvalResult:
    policy: str
    task: str
    policy_dir: Path
    result: dict          # RolloutResult.to_dict()
    seconds_train: float
    seconds_eval: float


def train_and_evaluate(policy: str, task: str, variant: str, dataset: Path, runs_dir: Path, run_name: str, *,
                       recipe: str = "quickstart.yaml", overrides: list[str] = (), encoder_id: str = "patch16",
                       seed: int = 0, trials: int = 20, eval_seeds: tuple[int, ...] = (0,), num_envs: int = 2,
                       videos: int = 1, eval_dir: Path | None = None) -> TrainEvalResult:
    from .evaluate import Checkpoint, evaluate_checkpoint, write_report
    from .evaluation.runner import RolloutConfig
    from .run_config import RunConfig
    from .train import train

    recipe_path = configs_dir() / recipe if not Path(recipe).exists() else Path(recipe)
    if not recipe_path.exists():
        raise FileNotFoundError(f"training recipe {recipe_path} not found (run from a clone of the repository)")
    all_overrides = [f"name={run_name}", f"output_dir={runs_dir}", f"seed={seed}", f"model.policy={policy}",
                     f"data.path={dataset}", f"data.encoder_id={encoder_id}", *overrides]
    # prism-nomem keeps its registered n=1 on the same windows (run_config's memory-budget rule)
    t0 = time.perf_counter()
    policy_dir = train(RunConfig.load(recipe_path, all_overrides))
    seconds_train = time.perf_counter() - t0

    eval_dir = Path(eval_dir or Path(runs_dir) / run_name / "eval")
    result_file = eval_dir / "eval.json"
    settings = {"checkpoint": str(policy_dir), "task": task, "variant": variant, "trials": trials,
                "eval_seeds": list(eval_seeds)}
    t0 = time.perf_counter()
    if result_file.exists():
        saved = json.loads(result_file.read_text())
        if saved.get("settings") == settings:
            return TrainEvalResult(policy, task, policy_dir, saved["tasks"][task], seconds_train, 0.0)
    ckpt = Checkpoint.load(policy_dir)
    ckpt.check_task(task)
    ckpt.check_layout(task, variant, 128)
    cfg = RolloutConfig(task=task, variant=variant, trials=trials, seeds=eval_seeds, num_envs=num_envs,
                        video_trials=videos)
    rollout = evaluate_checkpoint(ckpt, cfg)
    write_report([rollout], eval_dir, result_file, policy, str(policy_dir), ckpt.memory_stride,
                 extra={"settings": settings})
    return TrainEvalResult(policy, task, policy_dir, rollout.to_dict(), seconds_train, time.perf_counter() - t0)
