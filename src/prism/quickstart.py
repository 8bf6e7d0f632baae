"""The main job, end to end on a fresh machine: does memory matter?

    prism quickstart [--smoke] [--json outputs/quickstart/result.json]

1. collect expert demonstrations of one lite ReMemBench task (parallel, resumable),
2. encode every frame once with a frozen encoder (feature cache),
3. train PRISM and PRISM-without-memory (``prism-nomem``, memory budget n=1) with the same
   recipe, data and seed,
4. evaluate both in closed loop on held-out seeds,
5. print the table; save result JSON, a success plot, rollout videos and the gate trace.

Every stage resumes: rerunning after an interruption keeps finished demonstrations, the
feature cache and training checkpoints. ``--smoke`` runs the same path at toy size (minutes).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

DEFAULT_TASK = "WashAndReturnToContainer"
POLICIES = ("prism", "prism-nomem")


@dataclass
class QuickstartConfig:
    task: str = DEFAULT_TASK
    variant: str = "lite"
    episodes: int = 160
    workers: int = 2
    collect_seed: int = 0
    encoder_id: str = "patch4"
    recipe: str = "quickstart.yaml"
    train_steps: int | None = None  # optimizer steps per policy (None: the recipe's train.max_steps, 2000)
    train_overrides: list[str] = field(default_factory=list)
    train_processes: int = 2  # the two policies train side by side (one torch thread each)
    eval_trials: int = 20
    eval_seeds: tuple[int, ...] = (0,)
    num_envs: int = 2
    batched_inference: bool = False  # run the parallel environments through the policy as one batch
    videos: int = 1
    out: Path = Path("outputs/quickstart")
    data_from: Path | None = None  # an earlier quickstart's OUT/data: reuse its demos and cache
    smoke: bool = False

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.data_from = Path(self.data_from) if self.data_from is not None else None
        self.eval_seeds = tuple(self.eval_seeds)
        if self.train_steps is not None and self.train_steps < 1:
            raise ValueError(f"train_steps must be >= 1, got {self.train_steps}")
        for name in ("episodes", "workers", "eval_trials", "num_envs", "train_processes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.videos < 0:
            raise ValueError(f"videos must be >= 0, got {self.videos}")

    @classmethod
    def smoke_test(cls, **kw) -> "QuickstartConfig":
        base = dict(episodes=3, eval_trials=2, videos=1, smoke=True, train_steps=20,
                    train_overrides=["train.batch_size=4", "train.warmup_steps=2",
                                     "train.checkpoint_every=10", "train.log_every=5",
                                     "model.d_model=32", "model.head_hidden=64"])
        base.update(kw)
        return cls(**base)


def _stage(msg: str) -> None:
    print(f"\n== {msg}", flush=True)


def run_quickstart(cfg: QuickstartConfig) -> dict:
    from .evaluation.report import markdown_table, plot_gate_trace
    from .pipeline import (check_tasks, check_training, data_dir_for, evaluate_policy, prepare_data, run_config_for,
                           train_in_parallel)

    check_tasks([cfg.task])
    steps = [f"train.max_steps={cfg.train_steps}"] if cfg.train_steps is not None else []
    overrides = [*steps, *cfg.train_overrides]  # the user's overrides come last and win
    check_training(POLICIES, cfg.recipe, overrides, cfg.encoder_id)
    data_dir = data_dir_for(cfg.out, cfg.data_from, [cfg.task], cfg.variant)
    cfg.out.mkdir(parents=True, exist_ok=True)
    _stage(f"collect {cfg.episodes} expert demonstrations of {cfg.task}-{cfg.variant}, encode their frames "
           f"with {cfg.encoder_id!r}")
    t0 = time.perf_counter()
    dataset = prepare_data(cfg.task, cfg.variant, cfg.episodes, data_dir, workers=cfg.workers,
                           seed=cfg.collect_seed, encoder_id=cfg.encoder_id)
    timings = {"data_s": time.perf_counter() - t0}
    rows, evals, traces = [], {}, {}
    _stage(f"train {' and '.join(POLICIES)} with the same recipe, data and seed"
           + (f", {cfg.train_processes} at a time in parallel processes" if cfg.train_processes > 1 else ""))
    run_configs = [run_config_for(name, dataset, cfg.out / "runs", name, recipe=cfg.recipe,
                                  overrides=overrides, encoder_id=cfg.encoder_id) for name in POLICIES]
    t1 = time.perf_counter()
    trained = train_in_parallel(run_configs, processes=cfg.train_processes)
    timings["train_s"] = time.perf_counter() - t1  # wall time of the stage (the runs overlap)
    train_seconds = {name: seconds for name, (_, seconds) in zip(POLICIES, trained)}
    for name, (policy_dir, _) in zip(POLICIES, trained):
        _stage(f"evaluate {name}: {cfg.eval_trials * len(cfg.eval_seeds)} closed-loop trials")
        result, seconds = evaluate_policy(name, cfg.task, cfg.variant, policy_dir, cfg.out / "eval" / name,
                                          trials=cfg.eval_trials, eval_seeds=cfg.eval_seeds, num_envs=cfg.num_envs,
                                          videos=cfg.videos, batched_inference=cfg.batched_inference)
        timings[f"eval_{name}_s"] = seconds
        evals[name] = {"success": result["success"], "trials": result["trials"], "successes": result["successes"],
                       "reached_decision": result.get("reached_decision"), "milestones": result.get("milestones", {}),
                       "memory_failures": result.get("memory_failures"), "checkpoint": str(policy_dir)}
        rows.append({"policy": name, **result})
        traces[name] = result.get("gate_trace", [])
    table = markdown_table(rows)
    plot_success(evals, cfg.out / "success.png", f"{cfg.task}-{cfg.variant}")
    plot_gate_trace(traces, cfg.out / "gate_trace.png", title=f"mean gate per step, {cfg.task}-{cfg.variant}")
    out = {"task": cfg.task, "variant": cfg.variant, "policies": evals,
           "memory_gain": evals["prism"]["success"] - evals["prism-nomem"]["success"],
           "episodes": cfg.episodes, "eval_seeds": list(cfg.eval_seeds), "encoder_id": cfg.encoder_id,
           "smoke": cfg.smoke, "data_dir": str(data_dir), "timings_s": timings,
           "train_seconds_per_policy": train_seconds,
           "total_s": time.perf_counter() - t0,
           "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}}
    print("\n" + table)
    print(f"memory gain (prism - prism-nomem): {out['memory_gain']:+.2f}   total {out['total_s'] / 60:.1f} min")
    return out


def plot_success(evals: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(evals)
    vals = [evals[n]["success"] for n in names]
    fig, ax = plt.subplots(figsize=(4.2, 3.2))
    bars = ax.bar(names, vals, color=["#3b7dd8", "#999999"][: len(names)])
    for b, n in zip(bars, names):
        ax.text(b.get_x() + b.get_width() / 2, b.get_height() + 0.02,
                f"{evals[n]['successes']}/{evals[n]['trials']}", ha="center", fontsize=9)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("closed-loop success")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .evaluate import add_environment_arguments

    p.add_argument("--task", default=DEFAULT_TASK, help=f"lite ReMemBench task (default {DEFAULT_TASK})")
    p.add_argument("--episodes", type=int, help="demonstrations to collect (default 160; --smoke: 3)")
    p.add_argument("--steps", type=int,
                   help="training steps per policy (default: the recipe's 2000; --smoke: 20)")
    p.add_argument("--trials", type=int,
                   help="closed-loop trials per policy and evaluation seed (default 20; --smoke: 2)")
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[0],
                   help="evaluation seeds (default 0; disjoint from the collection seeds)")
    p.add_argument("--workers", type=int, default=2, help="collection processes")
    add_environment_arguments(p)
    p.add_argument("--videos", type=int, help="rollouts per policy saved as MP4 (default 1; 0: none)")
    p.add_argument("--train-processes", type=int, default=2,
                   help="policies trained at once, one process and one torch thread each (default 2; 1: in turn)")
    p.add_argument("--encoder", help="frozen encoder id for the feature cache (default patch4)")
    p.add_argument("--out", type=Path, default=Path("outputs/quickstart"), help="output folder")
    p.add_argument("--data-from", type=Path,
                   help="an earlier quickstart's OUT/data folder: train on its demonstrations and feature cache "
                        "instead of collecting again (e.g. to compare training seeds: seed=1)")
    p.add_argument("--json", type=Path, help="result file (default: <out>/result.json)")
    p.add_argument("--smoke", action="store_true", help="toy sizes: the whole path in a few minutes")
    p.add_argument("overrides", nargs="*", help="training overrides for both policies, e.g. train.max_steps=300")


def run(args: argparse.Namespace) -> int:
    kw = dict(task=args.task, workers=args.workers, out=args.out, train_processes=args.train_processes,
              eval_seeds=tuple(args.eval_seeds), data_from=args.data_from, num_envs=args.num_envs,
              batched_inference=args.batched_inference)
    if args.videos is not None:
        kw["videos"] = args.videos
    if args.episodes is not None:
        kw["episodes"] = args.episodes
    if args.steps is not None:
        kw["train_steps"] = args.steps
    if args.trials is not None:
        kw["eval_trials"] = args.trials
    if args.encoder:
        kw["encoder_id"] = args.encoder
    cfg = QuickstartConfig.smoke_test(**kw) if args.smoke else QuickstartConfig(**kw)
    cfg.train_overrides = [*cfg.train_overrides, *args.overrides]
    result = run_quickstart(cfg)
    path = args.json or cfg.out / "result.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    print(f"wrote {path}, {cfg.out / 'success.png'}, {cfg.out / 'gate_trace.png'} and videos under {cfg.out / 'eval'}")
    return 0
