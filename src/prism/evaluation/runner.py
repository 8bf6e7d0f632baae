"""Closed-loop rollouts: trials in waves of parallel env workers, crashes retried, seeds stated.

Evaluation seeds are disjoint from collection seeds by construction: trial i of seed s runs
the env with seed ``EVAL_SEED_BASE + EVAL_SEED_STRIDE * s + i`` (collection uses seeds below 10^6).
"""

from __future__ import annotations

import atexit
import os
import pickle
import threading
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm.auto import tqdm

from .agents import ExpertAgent, PolicyAgent
from .workers import EnvCrash, EnvSpec, EnvWorker

if TYPE_CHECKING:
    from .journal import TrialJournal

EVAL_SEED_BASE = 1_000_000
EVAL_SEED_STRIDE = 10_000  # trials per evaluation seed, at most
DEFAULT_CAMERA_SIZE = 128


def eval_seed_of(trial_seed: int) -> int:
    """The evaluation seed s whose trial ran on env seed ``trial_seed`` (the inverse of trial_seeds)."""
    return (trial_seed - EVAL_SEED_BASE) // EVAL_SEED_STRIDE


def trial_index_of(trial_seed: int) -> int:
    """Which trial of its evaluation seed ran on env seed ``trial_seed`` (0 for the first)."""
    return (trial_seed - EVAL_SEED_BASE) % EVAL_SEED_STRIDE


@dataclass
class RolloutConfig:
    task: str
    variant: str = "lite"
    trials: int = 10
    seeds: tuple[int, ...] = (0,)
    num_envs: int = 2
    max_steps: int | None = None
    video_trials: int = 2
    retries: int = 2
    camera_size: int | None = None  # None: DEFAULT_CAMERA_SIZE (prism eval: what the checkpoint needs)
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.seeds = tuple(int(s) for s in self.seeds)
        for name in ("trials", "num_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.seeds:
            raise ValueError("seeds must name at least one evaluation seed")
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")

    @property
    def env_id(self) -> str:
        return f"remembench/{self.task}-{self.variant}-v0"

    def trial_seeds(self) -> list[int]:
        return [EVAL_SEED_BASE + EVAL_SEED_STRIDE * s + i for s in self.seeds for i in range(self.trials)]


@dataclass
class TrialResult:
    seed: int
    success: bool
    steps: int
    attempts: int = 1
    error: str | None = None
    memory_value: object = None  # the task's memory variable this trial (from info; for analysis only)
    # the episode reached a decision step (the task's info flag): a failure that never got there is
    # a manipulation failure, one that did is a wrong (or unfinished) memory-dependent choice
    reached_decision: bool = False
    # the task's progress milestones this trial reached (info["milestones"], latched by the env):
    # where a failure stopped, and whether its memory-dependent choice was right
    milestones: dict[str, bool] = field(default_factory=dict)
    # the trial made its memory-dependent choice wrongly (info["memory_error"]: the wrong drawer, a timer
    # early or late, ...); None where the env does not say
    memory_error: bool | None = None


@dataclass
class RolloutResult:
    task: str
    variant: str
    agent: str
    trials: list[TrialResult]
    videos: dict[int, list[np.ndarray]] = field(default_factory=dict, repr=False)  # trial seed -> frames
    gate_trace: list[float] = field(default_factory=list)

    @property
    def completed(self) -> list[TrialResult]:
        return [t for t in self.trials if t.error is None]

    @property
    def success_rate(self) -> float:
        done = self.completed
        return sum(t.success for t in done) / len(done) if done else float("nan")

    def to_dict(self) -> dict:
        done = self.completed
        return {"task": self.task, "variant": self.variant, "agent": self.agent, "success": self.success_rate,
                "successes": sum(t.success for t in done), "trials": len(done),
                "failed_trials": len(self.trials) - len(done),
                "reached_decision": sum(t.reached_decision for t in done),
                "milestones": milestone_counts(done), "memory_failures": memory_failures(done),
                "seeds": [t.seed for t in self.trials], "per_trial": [asdict(t) for t in self.trials],
                "gate_trace": self.gate_trace}


def memory_failures(trials: list[TrialResult]) -> int | None:
    """How many of ``trials`` failed after a memory error (None: the env does not say for every trial, e.g. a
    resumed evaluation whose journal was written before trials recorded it)."""
    if any(t.memory_error is None for t in trials):
        return None
    return sum(1 for t in trials if not t.success and t.memory_error)


def _flag(value) -> bool | None:
    return None if value is None else bool(value)


def milestone_counts(trials: list[TrialResult]) -> dict[str, int]:
    """How many of ``trials`` reached each milestone (in the task's order)."""
    counts: dict[str, int] = {}
    for t in trials:
        for name, hit in t.milestones.items():
            counts[name] = counts.get(name, 0) + int(bool(hit))
    return counts


def plain_value(v):
    """A JSON-friendly copy of a memory value (numpy scalars and arrays become Python values)."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def _frame(obs: dict) -> np.ndarray | None:
    imgs = [v for k, v in sorted(obs.items()) if k.endswith("_image") and isinstance(v, np.ndarray)]
    return np.concatenate(imgs, axis=1) if imgs else None


class _Pool:
    def __init__(self, spec: EnvSpec, size: int):
        self.spec = spec
        self.workers: list[EnvWorker | None] = [None] * size
        self.owner_pid = os.getpid()  # a forked child must neither use nor stop its parent's workers

    def get(self, i: int) -> EnvWorker:
        w = self.workers[i]
        if w is None or not w.alive:
            if w is not None:
                w.close()
            w = self.workers[i] = EnvWorker(self.spec)
        return w

    def current(self, i: int) -> EnvWorker:
        """The worker of slot i mid-episode: never silently replaced by a fresh, un-reset env."""
        w = self.workers[i]
        if w is None:
            raise EnvCrash(f"env worker {i} for {self.spec.env_id} is gone")
        return w

    def drop(self, i: int) -> None:
        if self.workers[i] is not None:
            self.workers[i].close()
            self.workers[i] = None

    def close(self) -> None:
        for i in range(len(self.workers)):
            self.drop(i)

    def resize(self, size: int) -> None:
        for i in range(size, len(self.workers)):
            self.drop(i)
        self.workers = self.workers[:size] + [None] * (size - len(self.workers))


# The last evaluation's env workers stay alive in this process (one pool at most), so the next
# evaluation of the same env spec (another checkpoint, more seeds, the validation seeds of a grid)
# borrows them instead of paying seconds per worker for robosuite's imports and the kitchen's
# model compile. Every trial resets its env with its own seed, as one evaluation's waves already do.
_idle_pool: _Pool | None = None
_idle_lock = threading.Lock()


def _take_idle_pool() -> _Pool | None:
    """The kept pool, now no longer kept; None if there is none or it is another process's."""
    global _idle_pool
    with _idle_lock:
        idle, _idle_pool = _idle_pool, None
    return idle if idle is not None and idle.owner_pid == os.getpid() else None


def _borrow_pool(spec: EnvSpec, size: int) -> _Pool:
    idle = _take_idle_pool()
    if idle is not None and pickle.dumps(idle.spec) == pickle.dumps(spec):
        idle.resize(size)
        return idle
    if idle is not None:
        idle.close()
    return _Pool(spec, size)


def _keep_pool(pool: _Pool) -> None:
    """Keep a pool whose evaluation finished normally (no worker mid-command) for the next one."""
    global _idle_pool
    with _idle_lock:
        old, _idle_pool = _idle_pool, pool
    if old is not None:
        old.close()


@atexit.register
def close_idle_env_workers() -> None:
    """Stop the env workers kept for a next evaluation (also run at exit)."""
    idle = _take_idle_pool()
    if idle is not None:
        idle.close()


def run_rollouts(agent: PolicyAgent | ExpertAgent, cfg: RolloutConfig, progress: bool = True,
                 pool: _Pool | None = None, journal: "TrialJournal | None" = None) -> RolloutResult:
    """Run ``cfg.trials x len(cfg.seeds)`` closed-loop trials; returns per-trial outcomes.

    ``journal`` (a ``prism.evaluation.journal.TrialJournal``): every finished trial is written down
    there, and the trials it already holds are not run again, so an interrupted evaluation resumes.
    A trial does not depend on the trials run beside it (a ``PolicyAgent`` streams each environment
    alone unless ``batched``), so on one machine a resumed evaluation gives the uninterrupted one's
    trials; its videos (keyed by trial seed) are of the first trials run in the last sitting."""
    kwargs = {"camera_size": cfg.camera_size or DEFAULT_CAMERA_SIZE, **cfg.env_kwargs}
    spec = EnvSpec(cfg.env_id, kwargs, expert=getattr(agent, "expert_kwargs", None))
    seeds = cfg.trial_seeds()
    done, gate_trace = journal.load() if journal is not None else ({}, [])
    results: dict[int, TrialResult] = {s: done[s] for s in seeds if s in done}
    queue = [(seed, 1) for seed in seeds if seed not in results]
    videos: dict[int, list[np.ndarray]] = {}
    bar = tqdm(total=len(seeds), initial=len(results), desc=f"eval {cfg.task}-{cfg.variant}",
               disable=not progress, leave=False)
    own_pool = pool is None
    pool = pool or _borrow_pool(spec, cfg.num_envs)
    finished = False
    try:
        while queue:
            wave, queue = queue[: cfg.num_envs], queue[cfg.num_envs:]
            outcome = _run_wave(agent, pool, wave, cfg, record_video=len(videos) < cfg.video_trials)
            for (seed, attempt), (res, frames) in zip(wave, outcome["trials"]):
                if res.error is not None and attempt <= cfg.retries:
                    queue.append((seed, attempt + 1))  # retried in a later wave, same seed
                    continue
                res.attempts = attempt
                results[seed] = res
                if journal is not None:
                    journal.add_trial(res)
                bar.update(1)
                if frames and len(videos) < cfg.video_trials:
                    videos[seed] = frames
            if not gate_trace and outcome["gate_trace"]:
                gate_trace = outcome["gate_trace"]
                if journal is not None:
                    journal.add_gate_trace(gate_trace)
        finished = True
    finally:
        bar.close()
        if own_pool and finished:
            _keep_pool(pool)
        elif own_pool:
            pool.close()  # interrupted: a worker may be mid-command
    ordered = [results[s] for s in seeds]
    return RolloutResult(cfg.task, cfg.variant, agent.kind, ordered, videos, gate_trace)


def _run_wave(agent, pool: _Pool, wave: list[tuple[int, int]], cfg: RolloutConfig, record_video: bool) -> dict:
    n = len(wave)
    obs: list[dict | None] = [None] * n
    infos: list[dict | None] = [None] * n
    active = [True] * n
    success = [False] * n
    decided = [False] * n
    steps = [0] * n
    errors: list[str | None] = [None] * n
    frames: list[list[np.ndarray]] = [[] for _ in range(n)]
    horizon = cfg.max_steps

    def fail(i: int, e: Exception) -> None:
        errors[i], active[i] = str(e), False
        pool.drop(i)

    for i, (seed, _) in enumerate(wave):
        try:
            pool.get(i).send("reset", seed)
        except EnvCrash as e:
            fail(i, e)
    for i in range(n):
        if active[i]:
            try:
                obs[i], infos[i] = pool.current(i).recv()
            except EnvCrash as e:
                fail(i, e)
    if record_video:
        for i in range(n):
            if active[i] and (f := _frame(obs[i])) is not None:
                frames[i].append(f)
    agent.reset(n)
    gate_trace: list[float] = []
    while any(active):
        if isinstance(agent, PolicyAgent):
            # finished envs are passed as None: the agent skips them (their actions are ignored)
            actions = agent.act([o if active[i] else None for i, o in enumerate(obs)],
                                [x if x is not None else {} for x in infos])
            if agent.gate_trace:
                g = agent.gate_trace[-1]
                gate_trace.append(float(np.mean([g[i] for i in range(n) if active[i]])))
            plan = [[("step", actions[i, j]) for j in range(actions.shape[1])] for i in range(n)]
        else:
            plan = [[("expert_step", None)] for _ in range(n)]
        for j in range(max(len(p) for p in plan)):
            live = [i for i in range(n) if active[i] and j < len(plan[i])]
            for i in live:
                try:
                    pool.current(i).send(*plan[i][j])
                except EnvCrash as e:
                    fail(i, e)
            for i in live:
                if not active[i]:
                    continue
                try:
                    o, _, term, trunc, info = pool.current(i).recv()
                except EnvCrash as e:
                    fail(i, e)
                    continue
                obs[i], infos[i] = o, info
                steps[i] += 1
                success[i] |= bool(info.get("success", False))
                decided[i] |= bool(info.get("memory_needed", info.get("decision_step", False)))
                if record_video and (f := _frame(o)) is not None:
                    frames[i].append(f)
                if term or trunc or success[i] or (horizon is not None and steps[i] >= horizon):
                    active[i] = False
    trials = [(TrialResult(seed, success[i] and errors[i] is None, steps[i], error=errors[i],
                           memory_value=plain_value((infos[i] or {}).get("memory_value")),
                           reached_decision=decided[i],
                           milestones=dict((infos[i] or {}).get("milestones") or {}),
                           memory_error=_flag((infos[i] or {}).get("memory_error"))), frames[i])
              for i, (seed, _) in enumerate(wave)]
    return {"trials": trials, "gate_trace": gate_trace if isinstance(agent, PolicyAgent) else []}
