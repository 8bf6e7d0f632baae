"""Closed-loop evaluation of a trained policy in ReMemBench.

    prism eval runs/quickstart/policy --task CookMeat --trials 20 --seeds 0 1 --json out/eval.json
    prism eval runs/seed0/policy runs/seed1/policy runs/seed2/policy --task CookMeat ...   # an ensemble

Rollouts stream the policy (``reset`` + ``select_action``, one call every memory stride,
executing that many actions of each chunk) with environments in parallel subprocesses. A
crashed environment is reported and its trial retried. Writes per-task and per-category
success with trial counts (JSON + markdown), MP4s of the first trials, and the mean
post-attention gate value per step (PNG). Evaluation seeds never overlap collection seeds.
Several checkpoints act as one ensemble: their chunks are averaged (``--ensemble median``: the
elementwise median) at every call.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .evaluation.agents import ENSEMBLE_REDUCTIONS, EnsembleAgent, PolicyAgent
from .evaluation.report import category_table, markdown_table, plot_gate_trace, write_json, write_videos
from .evaluation.runner import DEFAULT_CAMERA_SIZE, RolloutConfig, RolloutResult, TrialResult, run_rollouts
from .train import TRAINING_DATA_FILE

CATEGORY_NAMES = {"spatial": "spatial", "prospective": "prospective", "associative": "object-associative",
                  "object_set": "object-set"}


class EvaluationError(ValueError):
    """The checkpoint and the requested evaluation do not fit together."""


def task_category(task: str) -> str:
    from remembench.registry import TASKS, task_class

    cls = task_class(task)
    return getattr(cls, "category", None) or CATEGORY_NAMES.get(TASKS[task][0].rsplit(".", 1)[-1], "uncategorised")


@dataclass
class Checkpoint:
    """A policy folder plus what the evaluator needs to feed it: the observation adapter and the
    training data's memory stride and tasks."""

    path: Path
    policy: Any
    adapter: Any
    memory_stride: int
    tasks: list[str]
    camera_size: int | None = None  # the training demonstrations' camera image side, where recorded
    weights_sha256: str | None = None  # folder_fingerprint(path), computed once on first use

    def fingerprint(self) -> str:
        """sha256 over the policy folder's files: which weights these are (a policy retrained in place is
        another policy). Read once per checkpoint."""
        from .evaluation.journal import folder_fingerprint

        if self.weights_sha256 is None:
            self.weights_sha256 = folder_fingerprint(self.path)
        return self.weights_sha256

    @classmethod
    def load(cls, path: str | Path, memory_stride: int | None = None) -> "Checkpoint":
        from .data.observation_adapter import ADAPTER_FILE, ObservationAdapter
        from .policies import load_policy

        path = Path(path)
        if not (path / "config.json").exists() and (path / "policy" / "config.json").exists():
            path = path / "policy"  # a run folder was given
        policy = load_policy(path)
        adapter_file = path / ADAPTER_FILE
        if not adapter_file.exists():
            raise EvaluationError(f"{adapter_file} is missing: the evaluator needs the observation adapter the "
                                  "policy was trained with (written by `prism train`)")
        adapter = ObservationAdapter.load(adapter_file)
        info = {}
        if (path / TRAINING_DATA_FILE).exists():
            info = json.loads((path / TRAINING_DATA_FILE).read_text())
        stride = memory_stride or int(info.get("memory_stride", 1))
        size = info.get("camera_size")
        return cls(path, policy, adapter, stride, list(info.get("tasks", [])), int(size) if size else None)

    def history_dataset(self, path: str | Path, memory_steps: int, **kwargs: Any):
        """``path``'s demonstrations as this checkpoint reads them: its encoder (cached features or
        pixels), memory stride, state keys, cameras, instruction encoder and chunk size, in
        ``memory_steps``-step "cover" windows (offline analysis: probes teacher-force held-out
        demonstrations through the policy). ``kwargs`` go to HistoryDataset (e.g. ``demos``)."""
        from .data.sampler import HistoryDataset
        from .encoders.text import encoder_of_id

        a, cfg = self.adapter, self.policy.config
        text = encoder_of_id(a.text_encoder) if a.text_encoder else None
        options = dict(encoder_id=a.encoder_id, memory_steps=memory_steps, memory_stride=self.memory_stride,
                       chunk_size=cfg.chunk_size, text_dim=cfg.text_dim, state_keys=list(a.state_keys),
                       cameras=list(a.cameras), text_encoder=text, windows="cover")
        return HistoryDataset(path, **{**options, **kwargs})

    def check_task(self, task: str, allow_other: bool = False) -> None:
        if self.tasks and task not in self.tasks and not allow_other:
            raise EvaluationError(f"checkpoint {self.path} was trained on {self.tasks}, not on {task!r}; "
                                  "evaluate one of those, or pass --allow-other-task to run it anyway")

    @property
    def image_size(self) -> int | None:
        """The camera image side the policy's own vision encoder was built for; None when it reads
        frozen features (their encoder pools any image size)."""
        cfg = self.policy.config
        return int(cfg.image_size) if cfg.vision_encoder is not None else None

    def env_options(self) -> dict:
        """Env options the policy's inputs need beyond the defaults (privileged object coordinates)."""
        return {"object_coords": True} if self.adapter.object_coords else {}

    def check_layout(self, task: str, variant: str, camera_size: int) -> None:
        """Build one env and check its observation against the adapter and the policy config."""
        import numpy as np

        import remembench

        env = remembench.make(task, variant, camera_size=camera_size, **self.env_options())
        try:
            obs, _ = env.reset(seed=0)
        finally:
            env.close()
        missing = [k for k in self.adapter.state_keys if k not in obs]
        missing += [f"{c}_image" for c in self.adapter.cameras if f"{c}_image" not in obs]
        if missing:
            raise EvaluationError(f"{task}-{variant} observations lack {missing} that checkpoint {self.path} "
                                  f"reads; it was trained on another observation layout (env has {sorted(obs)})")
        state_dim = sum(int(np.asarray(obs[k]).size) for k in self.adapter.state_keys)
        if state_dim != self.policy.config.state_dim:
            raise EvaluationError(f"the adapter's state keys give {state_dim} values in {task}-{variant}, the "
                                  f"policy expects state_dim={self.policy.config.state_dim}: another observation layout")


def check_ensemble(ckpts: list[Checkpoint]) -> None:
    """Members of an ensemble are called together, so they must share a memory stride and env options."""
    strides = {c.memory_stride for c in ckpts}
    if len(strides) > 1:
        raise EvaluationError(f"ensemble members were trained with different memory strides "
                              f"{[(str(c.path), c.memory_stride) for c in ckpts]}; pass --memory-stride to call all at one")
    options = [c.env_options() for c in ckpts]
    if any(o != options[0] for o in options):
        raise EvaluationError(f"ensemble members need different environment options {options} "
                              "(some read privileged object coordinates); ensemble policies with the same inputs")
    dims = {c.policy.config.action_dim for c in ckpts}
    if len(dims) > 1:
        raise EvaluationError(f"ensemble members predict different action sizes {sorted(dims)}")


def camera_size_for(ckpts: list[Checkpoint], requested: int | None = None) -> int:
    """The camera image side to render for these checkpoints: what a policy with its own vision encoder
    was built for; else ``requested``; else the size the training demonstrations were rendered at
    (default DEFAULT_CAMERA_SIZE), so frozen features see what they saw in training. A requested size
    that a pixel policy cannot read is refused before any environment starts."""
    needed = {c.image_size for c in ckpts} - {None}
    if len(needed) > 1:
        raise EvaluationError(f"ensemble members encode camera images of different sizes "
                              f"{[(str(c.path), c.image_size) for c in ckpts]}; ensemble policies with the same inputs")
    if not needed:
        if requested is not None:
            return requested
        trained = {c.camera_size for c in ckpts} - {None}
        if len(trained) > 1:
            raise EvaluationError(f"ensemble members were trained on camera images of different sizes "
                                  f"{[(str(c.path), c.camera_size) for c in ckpts]}; pass --camera-size to choose one")
        return trained.pop() if trained else DEFAULT_CAMERA_SIZE
    size = needed.pop()
    if requested is not None and requested != size:
        pixel = next(c for c in ckpts if c.image_size == size)
        raise EvaluationError(f"checkpoint {pixel.path} encodes {size}x{size} camera images itself "
                              f"(vision_encoder={pixel.policy.config.vision_encoder!r}), not {requested}x{requested}; "
                              f"pass --camera-size {size} or leave it out")
    return size


def ensemble_name(ckpts: list[Checkpoint]) -> str:
    names = {c.policy.name for c in ckpts}
    return f"{names.pop() if len(names) == 1 else 'mixed'}-ensemble{len(ckpts)}"


def evaluate_checkpoint(ckpt: Checkpoint | list[Checkpoint], cfg: RolloutConfig, device: str = "cpu",
                        progress: bool = True, threads: int = 1, temporal_ensemble: float | None = None,
                        ensemble_reduce: str = "mean", journal: Path | None = None,
                        batched_inference: bool = False, reuse: dict | None = None) -> RolloutResult:
    """Closed-loop rollouts of a checkpoint, or of several acting as one ensemble (checked to fit together,
    their chunks combined by ``ensemble_reduce``). The thread count is fixed, and each environment runs
    through the policy alone (unless ``batched_inference``), because closed loops amplify float-level
    differences: the same seeds then give the same trials on the same machine, whatever ``cfg.num_envs``.

    ``journal``: a file where finished trials are written down; a rerun of the same evaluation (same
    checkpoint weights and settings) skips them (``prism.evaluation.journal``). ``reuse``: a saved
    result (``RolloutResult.to_dict()``) of the same evaluation on other seeds or trial counts, whose
    trials of this evaluation's seeds are taken into the journal instead of run again (needs ``journal``)."""
    import torch

    from .evaluation.journal import TrialJournal

    if reuse and journal is None:
        raise ValueError("evaluate_checkpoint: reuse needs a journal to take the earlier trials into")
    torch.set_num_threads(threads)
    ckpts = ckpt if isinstance(ckpt, list) else [ckpt]
    cfg = dataclasses.replace(cfg, camera_size=camera_size_for(ckpts, cfg.camera_size),
                              env_kwargs={**ckpts[0].env_options(), **cfg.env_kwargs})
    if journal is not None:
        # how many environments run side by side changes a trial only when they share a batch
        ignored = ("video_trials", "retries") + (() if batched_inference else ("num_envs",))
        # the weights by fingerprint, so the same folder named another way (relative, absolute) resumes
        identity = {"weights_sha256": [c.fingerprint() for c in ckpts],
                    "memory_stride": ckpts[0].memory_stride, "temporal_ensemble": temporal_ensemble,
                    "ensemble_reduce": ensemble_reduce if len(ckpts) > 1 else None, "device": str(device),
                    "threads": threads, "batched_inference": batched_inference,
                    **{k: v for k, v in dataclasses.asdict(cfg).items() if k not in ignored}}
        journal = TrialJournal(journal, identity)
        if reuse:  # an earlier evaluation's trials of these seeds, run by the same policy and settings
            wanted = set(cfg.trial_seeds())
            trials = []
            for t in reuse.get("per_trial", []):
                try:
                    trials += [TrialResult(**t)] if int(t["seed"]) in wanted else []
                except TypeError:  # written by another version of the evaluator: that trial runs again
                    pass
            first = cfg.trial_seeds()[:1] == [int(t) for t in reuse.get("seeds", [])[:1]]
            added = journal.add_finished(trials, reuse.get("gate_trace", []) if first else [])
            if added:
                print(f"[eval] {added} of the {len(wanted)} trials were run by an earlier evaluation with other "
                      "seeds or trial counts and are reused")
    if len(ckpts) == 1:
        agent = PolicyAgent(ckpts[0].policy, ckpts[0].adapter, memory_stride=ckpts[0].memory_stride, device=device,
                            temporal_ensemble=temporal_ensemble, batched=batched_inference)
    else:
        check_ensemble(ckpts)
        agent = EnsembleAgent([(c.policy, c.adapter) for c in ckpts], memory_stride=ckpts[0].memory_stride,
                              device=device, temporal_ensemble=temporal_ensemble, reduce=ensemble_reduce,
                              batched=batched_inference)
    return run_rollouts(agent, cfg, progress=progress, journal=journal)


def write_report(results: list[RolloutResult], out_dir: Path, json_path: Path, policy_name: str,
                 checkpoint: str, memory_stride: int, extra: dict | None = None) -> dict:
    cats = category_table(results, {r.task: task_category(r.task) for r in results})
    rows = [{"policy": policy_name, **r.to_dict()} for r in results]
    md = markdown_table(rows, cats)
    videos = []
    for r in results:
        videos += [str(p) for p in write_videos(r, out_dir / "videos")]
    gate_png = plot_gate_trace({f"{policy_name} {r.task}": r.gate_trace for r in results},
                               out_dir / f"gate_trace_{policy_name}.png", memory_stride=memory_stride)
    data = {"policy": policy_name, "checkpoint": checkpoint, "tasks": {r.task: r.to_dict() for r in results},
            "categories": cats, "videos": videos, "gate_trace_png": str(gate_png) if gate_png else None,
            "markdown": md, **(extra or {})}
    write_json(json_path, data)
    (out_dir / "results.md").write_text(md)
    return data


def add_environment_arguments(p: argparse.ArgumentParser) -> None:
    """How closed-loop evaluations run their environments: the same two options for prism eval, quickstart
    and experiment."""
    p.add_argument("--num-envs", type=int, default=2,
                   help="parallel evaluation environments, one process each (default 2; each runs through the "
                        "policy alone, so a trial's outcome does not depend on this number)")
    p.add_argument("--batched-inference", action="store_true",
                   help="run the parallel environments through the policy as one batch: faster on a GPU with many "
                        "environments, but a trial's outcome then depends on --num-envs (float arithmetic); "
                        "recorded with the results, which are kept apart from those run alone")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", type=Path, nargs="+",
                   help="policy folder written by `prism train` (or its run folder); several act as one ensemble")
    p.add_argument("--task", nargs="+", required=True, help="ReMemBench task name(s), e.g. CookMeat")
    p.add_argument("--variant", default="lite", choices=["lite", "full"])
    p.add_argument("--trials", type=int, default=10, help="trials per evaluation seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="evaluation seeds (trial i of seed s uses "
                   "env seed 1_000_000 + 10_000*s + i, disjoint from collection seeds)")
    p.add_argument("--json", type=Path, required=True, help="results file")
    p.add_argument("--out", type=Path, help="folder for videos, plots and results.md (default: beside --json)")
    add_environment_arguments(p)
    p.add_argument("--videos", type=int, default=2,
                   help="trials per task saved as MP4 (videos/<task>-<variant>-<agent>-seed<S>-trial<i>-<outcome>.mp4)")
    p.add_argument("--camera-size", type=int,
                   help=f"square camera image side (default: the size the checkpoint's training demonstrations were "
                        f"rendered at, where recorded, else {DEFAULT_CAMERA_SIZE}; a policy with its own vision "
                        "encoder reads only the size it was trained on)")
    p.add_argument("--memory-stride", type=int, help="override the training data's memory stride")
    p.add_argument("--retries", type=int, default=2, help="retries of a trial whose environment crashed")
    p.add_argument("--temporal-ensemble", type=float, metavar="M",
                   help="execute a weighted mean of the overlapping chunks' predictions for each step, weights "
                        "exp(-M * i), i = 0 the oldest (ACT's temporal ensembling; 0: plain mean); default off")
    p.add_argument("--ensemble", choices=ENSEMBLE_REDUCTIONS, default="mean",
                   help="with several checkpoints: combine their predicted chunks by this elementwise statistic "
                        "(each member streams its own memory and is fed the executed action)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--allow-other-task", action="store_true", help="evaluate on a task the checkpoint was not trained on")


def run(args: argparse.Namespace) -> int:
    from .pipeline import check_tasks

    try:
        check_tasks(args.task)
        ckpts = [Checkpoint.load(path, args.memory_stride) for path in args.checkpoint]
        camera_size = camera_size_for(ckpts, args.camera_size)
        for ckpt in ckpts:
            for t in args.task:
                ckpt.check_task(t, args.allow_other_task)
                ckpt.check_layout(t, args.variant, camera_size)
        if len(ckpts) > 1:
            check_ensemble(ckpts)
    except (EvaluationError, FileNotFoundError, KeyError, ValueError) as e:
        print(f"prism eval: {e}", file=sys.stderr)
        return 2
    ensemble = len(ckpts) > 1
    out_dir = args.out or args.json.parent
    identity = report_identity(ckpts, args.variant, camera_size, args.temporal_ensemble,
                               args.ensemble if ensemble else None, args.batched_inference, args.device)
    earlier = earlier_report(args.json, identity)  # its trials of these seeds are reused
    results = []
    for t in args.task:
        cfg = RolloutConfig(task=t, variant=args.variant, trials=args.trials, seeds=tuple(args.seeds),
                            num_envs=args.num_envs, video_trials=args.videos, retries=args.retries,
                            camera_size=camera_size)
        results.append(evaluate_checkpoint(ckpts, cfg, args.device, temporal_ensemble=args.temporal_ensemble,
                                           ensemble_reduce=args.ensemble, journal=trial_journal(args.json, t),
                                           batched_inference=args.batched_inference,
                                           reuse=(earlier or {}).get("tasks", {}).get(t)))
    if earlier is not None:
        keep_earlier_report(args.json, earlier, {r.task: {t.seed for t in r.trials} for r in results})
    # how the environments met the policy, as the grids record it: one batch makes outcomes depend on num_envs
    extra = {"temporal_ensemble": args.temporal_ensemble, "camera_size": camera_size,
             "inference": "batched" if args.batched_inference else "alone",
             **({"num_envs": args.num_envs} if args.batched_inference else {}),
             "eval_seeds": list(args.seeds), "trials": args.trials, "evaluation": identity}
    if ensemble:
        extra |= {"ensemble": [str(c.path) for c in ckpts], "ensemble_reduce": args.ensemble}
    name = ensemble_name(ckpts) if ensemble else ckpts[0].policy.name
    data = write_report(results, out_dir, args.json, name, ", ".join(str(c.path) for c in ckpts),
                        ckpts[0].memory_stride, extra=extra)
    for t in args.task:  # the report holds every trial now
        trial_journal(args.json, t).unlink(missing_ok=True)
    print(data["markdown"])
    print(f"wrote {args.json}")
    return 0


def report_identity(ckpts: list[Checkpoint], variant: str, camera_size: int, temporal_ensemble: float | None,
                    ensemble_reduce: str | None, batched_inference: bool, device: str) -> dict:
    """What a prism eval report's trials depend on besides their seeds: the weights and how they acted."""
    # the weights by their fingerprint, not their path: the same folder may be named another way
    return {"weights_sha256": [c.fingerprint() for c in ckpts],
            "memory_stride": ckpts[0].memory_stride, "variant": variant, "camera_size": camera_size,
            "temporal_ensemble": temporal_ensemble, "ensemble_reduce": ensemble_reduce,
            "inference": "batched" if batched_inference else "alone", "device": str(device)}


def earlier_report(json_path: Path, identity: dict) -> dict | None:
    """The report already at ``json_path`` if it evaluated the same weights the same way with each
    environment alone, so each of its trials is the trial of that env seed this run would give (batched
    trials depend on their batch-mates); else None."""
    if identity["inference"] != "alone" or not json_path.is_file():
        return None
    try:
        saved = json.loads(json_path.read_text())
    except json.JSONDecodeError:
        return None
    return saved if isinstance(saved, dict) and saved.get("evaluation") == identity else None


def keep_earlier_report(json_path: Path, earlier: dict, seeds_now: dict[str, set[int]]) -> Path | None:
    """Before the new report replaces ``earlier``: keep it beside if it holds a trial the new one does not
    (another task, or seeds or trials not run now), so no finished trial is lost."""
    lost = [t for t, r in earlier.get("tasks", {}).items()
            if not {int(x["seed"]) for x in r.get("per_trial", [])} <= seeds_now.get(t, set())]
    if not lost:
        return None
    kept = json_path.with_name(f"{json_path.stem}.seeds{'-'.join(map(str, earlier.get('eval_seeds', [])))}"
                               f"x{earlier.get('trials')}{json_path.suffix}")
    json_path.replace(kept)
    print(f"{json_path} held trials of {', '.join(lost)} that this evaluation does not run; kept as {kept.name}")
    return kept


def trial_journal(json_path: Path, task: str) -> Path:
    """Where ``prism eval --json PATH`` writes down finished trials until its report is written."""
    return json_path.with_name(f"{json_path.stem}.{task}.trials.jsonl")
