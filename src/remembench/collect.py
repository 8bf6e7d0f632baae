"""Collect scripted-expert demonstrations into one robomimic-layout HDF5 file.

    remembench collect TASK --episodes N --out FILE [--workers W] [--seed S] [--variant lite]

Runs the task's scripted expert in W subprocesses, keeps only successful episodes and writes
``data/demo_i/{actions, states, obs/<key>}`` with RoboCasa's key names (docs/interfaces.md
section 3). The instruction goes to ``ep_meta['lang']`` (as RoboCasa does) and
``ep_meta['instruction']``; every other observation key is stored.

Crash safety and resume
  Each finished episode is first written to its own file ``FILE.parts/episode_<i>.hdf5``
  (temporary name, then ``os.replace``); when all N exist they are merged into FILE, again
  through a temporary name. A kill -9 at any moment loses at most the episodes in flight; the
  part files are themselves valid robomimic files. Rerunning the same command collects only
  the missing episode indices and ends with exactly N demos, identical to an uninterrupted run.
  A larger N extends an existing FILE; the settings (task, variant, seed, camera size, ...)
  must match the ones FILE.parts / FILE were collected with.

Memory
  An episode is held in memory until it succeeds (failed attempts are never written): about
  2 x H x W x 3 bytes per control step per worker, ~30 MB for a 300-step lite episode at 128 px.

DAgger-style collection (--driver)
  A driver (e.g. a trained policy, ``prism dagger``) acts for the first K steps of each episode, K
  drawn per episode seed in ``--handover LO HI`` x the task horizon; the expert runs beside it all
  along (its plan follows the real state) and takes over at K. ``actions`` are the expert's at every
  step: labels for the states the driver led to. Episodes that do not end in success are discarded
  like failed expert attempts; ``ep_meta['handover_step']`` records K. With --replan the expert
  instead re-plans from the scene at K (the experts of RetrieveFruit, RetrieveOil,
  MicrowaveBreadsticks and RelocateBowls can): it skips what the driver already did and picks up
  what it holds; train on such files from the handover on (data.supervise_from_handover=true).

Seeds
  Episode i (0-based) tries env seeds ``episode_seed(S, i, attempt)`` for attempt = 0, 1, ...
  until the expert succeeds: ``2**31 + x % 2**31`` with x the first 32 bits of
  ``numpy.random.SeedSequence(S, spawn_key=(i, attempt))``, so collection seeds never meet
  evaluation seeds (all below 2**31). A failed attempt is discarded and the next seed is
  tried, so demo i depends only on (S, i), never on the number of workers or on
  interruptions. The seed and the attempt are recorded in ``ep_meta['seed']`` /
  ``ep_meta['attempt']``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib
import json
import os
import re
import selectors
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import h5py
import numpy as np

from .hdf5_writer import COMPRESSIONS, EpisodeRecord, merge_demo_sources, write_episode_file

try:  # advisory lock against two collections writing the same FILE; released by the kernel on kill
    import fcntl
except ImportError:  # pragma: no cover - non-POSIX
    fcntl = None

PART_PATTERN = re.compile(r"^episode_(\d+)\.hdf5$")
# Settings that decide what episode i contains: a resume must use the same ones.
RESUME_KEYS = ("task", "variant", "seed", "camera_size", "render", "horizon", "noise",
               "max_steps", "env_factory", "expert_factory", "object_coords", "perturb", "perturb_steps",
               "driver", "driver_args", "handover", "replan")
# what files written before a setting existed were collected with
RESUME_DEFAULTS = {"object_coords": False, "perturb": 0.0, "perturb_steps": 10.0, "driver": None,
                   "driver_args": None, "handover": None, "replan": False}
ARM_TRANSLATION = slice(0, 3)  # PandaOmron BASIC controller: arm dx, dy, dz (docs/interfaces.md section 1)


class CollectionError(RuntimeError):
    """A collection that cannot proceed; the message says why and what to do."""


# Collection seeds live in [2**31, 2**32): disjoint from every evaluation seed below 2**31
# (prism.evaluate uses 1_000_000 + 10_000*s + i), so no test episode is a training episode.
COLLECTION_SEED_BASE = 2**31
# with a driver: it hands over to the expert somewhere between 20 % and 80 % of the task horizon
DEFAULT_HANDOVER = (0.2, 0.8)


def episode_seed(seed: int, index: int, attempt: int) -> int:
    """Env/expert seed of attempt ``attempt`` at episode ``index`` of a collection seeded ``seed``."""
    bits = int(np.random.SeedSequence(seed, spawn_key=(index, attempt)).generate_state(1, np.uint32)[0])
    return COLLECTION_SEED_BASE + bits % COLLECTION_SEED_BASE


@dataclass
class CollectConfig:
    """Everything a collection run needs. ``env_factory`` / ``expert_factory`` are
    ``"module:function"`` import paths (picklable into worker processes); None uses
    ``remembench.make`` / ``remembench.make_expert``."""

    task: str
    episodes: int
    out: Path
    workers: int = 1
    seed: int = 0
    variant: str = "lite"
    camera_size: int = 128
    render: bool = True
    horizon: int | None = None
    noise: float = 0.0
    # DART-style execution perturbation: the env is stepped with the expert's action plus smooth
    # (Ornstein-Uhlenbeck) noise on the arm's translation, std ``perturb`` in action units with a
    # correlation time of ``perturb_steps`` control steps, scaled by how fast the expert is moving
    # (so it acts in transit and fades where the expert converges on a grasp or holds still);
    # ``actions`` keeps the expert's own (corrective) action, ``executed_actions`` what was
    # executed. Demos then show the expert recovering from drift, not one exact path per episode.
    perturb: float = 0.0
    perturb_steps: float = 10.0
    object_coords: bool = False  # also record obs/object_coords(_is_pad), for coordinate-memory baselines
    # DAgger-style collection: ``driver`` ("module:function", called as FUNC(env, driver_args) once per
    # worker) returns an object with reset(obs, info) and act(obs, info) -> action, e.g. a trained
    # policy. It drives each episode's first K control steps, K drawn per episode seed uniformly in
    # [handover[0], handover[1]] x the task horizon, and the expert (with ``perturb``) finishes the
    # episode; ``actions`` holds the expert's action at every step (the label of the states the driver
    # led to), ``executed_actions`` what was executed. Only episodes that end in success are kept.
    # ``replan``: at the handover the expert re-plans from the scene (``Expert.replan``: it skips what the
    # driver already did, picks up what it holds) instead of continuing the plan that ran beside the
    # driver; its labels before the handover stay that plan's, so train on such files with
    # ``data.supervise_from_handover=true``.
    driver: str | None = None
    driver_args: str | None = None
    handover: tuple[float, float] | None = None
    replan: bool = False
    max_attempts: int = 20
    max_steps: int = 20_000
    compression: str | None = "lzf"
    env_factory: str | None = None
    expert_factory: str | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if not isinstance(self.task, str) or not self.task:
            raise CollectionError(f"task must be a non-empty task name, got {self.task!r}")
        for name, low in (("episodes", 1), ("workers", 1), ("camera_size", 8), ("max_attempts", 1),
                          ("max_steps", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise CollectionError(f"{name} must be an integer >= {low}, got {value!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise CollectionError(f"seed must be an integer >= 0, got {self.seed!r}")
        if self.horizon is not None and (not isinstance(self.horizon, int) or self.horizon < 1):
            raise CollectionError(f"horizon must be None or an integer >= 1, got {self.horizon!r}")
        if not 0.0 <= float(self.noise):
            raise CollectionError(f"noise must be >= 0, got {self.noise!r}")
        if not (np.isfinite(self.perturb) and 0.0 <= float(self.perturb) <= 1.0):
            raise CollectionError(f"perturb must be in [0, 1] (action units), got {self.perturb!r}")
        if not (np.isfinite(self.perturb_steps) and float(self.perturb_steps) >= 1.0):
            raise CollectionError(f"perturb_steps must be >= 1 control step, got {self.perturb_steps!r}")
        self.perturb, self.perturb_steps = float(self.perturb), float(self.perturb_steps)
        if self.compression not in COMPRESSIONS:
            raise CollectionError(f"compression must be one of {COMPRESSIONS}, got {self.compression!r}")
        if self.driver is None and (self.driver_args is not None or self.handover is not None or self.replan):
            raise CollectionError("driver_args, handover and replan only apply with a driver (DAgger-style "
                                  "collection)")
        if not isinstance(self.replan, bool):
            raise CollectionError(f"replan must be True or False, got {self.replan!r}")
        if self.driver is not None:
            if self.handover is None:
                self.handover = DEFAULT_HANDOVER
            try:
                lo, hi = (float(v) for v in self.handover)
            except (TypeError, ValueError):
                raise CollectionError(f"handover must be two fractions of the horizon (LO, HI), got "
                                      f"{self.handover!r}") from None
            if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo <= hi <= 1.0):
                raise CollectionError(f"handover must satisfy 0 <= LO <= HI <= 1 (fractions of the task "
                                      f"horizon), got {self.handover!r}")
            self.handover = (lo, hi)
        for name in ("env_factory", "expert_factory", "driver"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or ":" not in value):
                raise CollectionError(f"{name} must be 'module:function', got {value!r}")
        if self.out.suffix.lower() not in (".hdf5", ".h5", ".hdf"):
            raise CollectionError(f"--out {self.out} should end in .hdf5 (or .h5)")

    def settings(self) -> dict[str, Any]:
        """What a resumed run must agree on (workers and N may change between runs); JSON types."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k in RESUME_KEYS for v in [getattr(self, k)]}

    @property
    def parts_dir(self) -> Path:
        return self.out.with_name(self.out.name + ".parts")

    def env_options(self) -> dict[str, Any]:
        options: dict[str, Any] = {"camera_size": self.camera_size, "render": self.render}
        if self.object_coords:
            options["object_coords"] = True
        if self.horizon is not None:
            options["horizon"] = self.horizon
        return options


# ----------------------------------------------------------------------------- env + expert

def _resolve(spec: str) -> Callable:
    module, _, name = spec.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise CollectionError(f"cannot import factory {spec!r}: {e}") from e


def _default_env_factory(task: str, variant: str, **options: Any):
    import remembench

    return remembench.make(task, variant=variant, **options)


class _Perturbation:
    """Smooth noise added to the arm's translation command (an AR(1) / discretised OU process),
    scaled by the command's speed (its largest translation component, at most 1)."""

    def __init__(self, std: float, steps: float, seed: int):
        self.std, self.active = std, std > 0
        self.rho = float(np.exp(-1.0 / steps))
        self.rng = np.random.default_rng([int(seed), 0x5EED])  # reproducible per episode seed
        self.state = np.zeros(3)

    def __call__(self, action: np.ndarray) -> np.ndarray:
        if not self.active:
            return action
        self.state = self.rho * self.state + np.sqrt(1 - self.rho ** 2) * self.rng.normal(0.0, self.std, 3)
        out = action.copy()
        speed = min(1.0, float(np.abs(action[ARM_TRANSLATION]).max()))
        out[ARM_TRANSLATION] = np.clip(out[ARM_TRANSLATION] + speed * self.state, -1.0, 1.0)
        return out


def _default_expert_factory(env, noise: float, seed: int):
    import remembench

    return remembench.make_expert(env, noise=noise, seed=seed)


def _jsonable_env_args(env, cfg: CollectConfig) -> dict[str, Any]:
    unwrapped = env.unwrapped
    env_args = dict(unwrapped.env_args()) if hasattr(unwrapped, "env_args") else {}
    # robomimic's loaders read these three keys of env_args.
    env_args.setdefault("env_name", f"remembench/{cfg.task}-{cfg.variant}-v0")
    env_args.setdefault("type", 2)  # robomimic EnvType.GYM_TYPE: a gym(nasium)-made env
    env_args.setdefault("env_kwargs", cfg.env_options())
    return env_args


class EpisodeRunner:
    """Builds one env and rolls out the expert episode by episode (one per process)."""

    def __init__(self, cfg: CollectConfig):
        self.cfg = cfg
        make_env = _resolve(cfg.env_factory) if cfg.env_factory else _default_env_factory
        self.make_expert = _resolve(cfg.expert_factory) if cfg.expert_factory else _default_expert_factory
        self.env = make_env(cfg.task, cfg.variant, **cfg.env_options())
        self.env_args = _jsonable_env_args(self.env, cfg)
        self.action_shape = tuple(self.env.action_space.shape)
        self.driver = _resolve(cfg.driver)(self.env, cfg.driver_args) if cfg.driver else None
        self.failed_attempts = 0

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.env.close()

    def handover_step(self, seed: int) -> int:
        """The control step at which the driver hands the episode from ``seed`` to the expert (0: no driver)."""
        if self.driver is None:
            return 0
        horizon = int(getattr(self.env.unwrapped, "horizon", None) or self.cfg.max_steps)
        lo, hi = self.cfg.handover
        rng = np.random.default_rng([int(seed), 0xDA66E])  # reproducible per episode seed
        return int(rng.integers(round(lo * horizon), round(hi * horizon) + 1))

    def _driver_action(self, obs, info) -> np.ndarray:
        action = np.asarray(self.driver.act(obs, info), dtype=np.float32)
        if action.shape != self.action_shape or not np.isfinite(action).all():
            raise CollectionError(f"the driver returned an action of shape {action.shape} (finite: "
                                  f"{bool(np.isfinite(action).all())}); the {self.cfg.task} env expects finite "
                                  f"actions of shape {self.action_shape}")
        return action

    def rollout(self, seed: int) -> tuple[EpisodeRecord | None, dict[str, Any]]:
        """One expert episode from ``seed`` (with a driver: the driver acts for the first
        ``handover_step(seed)`` steps, the expert labels every step); None when it failed."""
        env, unwrapped = self.env, self.env.unwrapped
        obs, info = env.reset(seed=seed)
        expert = self.make_expert(env, self.cfg.noise, seed)
        if self.cfg.replan and not getattr(expert, "REPLANS", False):
            raise CollectionError(f"the {self.cfg.task} expert ({type(expert).__name__}) cannot re-plan from the "
                                  "scene; collect without --replan (its plan then continues beside the driver)")
        expert.reset(obs, info)
        handover = self.handover_step(seed)
        if self.driver is not None:
            self.driver.reset(obs, info)
        instruction = str(obs.get("instruction", ""))
        keys = [k for k in obs if k != "instruction"]
        frames: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        states, actions, executed, rewards = [], [], [], []
        perturbation = _Perturbation(self.cfg.perturb, self.cfg.perturb_steps, seed)
        success = False
        for t in range(self.cfg.max_steps):
            states.append(np.asarray(unwrapped.get_state(), dtype=np.float64).ravel())
            for k in keys:
                frames[k].append(np.asarray(obs[k]))
            if self.cfg.replan and t == handover and t > 0:  # take over from the scene the driver left
                expert.replan(obs, info)
            action = np.asarray(expert.act(obs, info), dtype=np.float32)
            if action.shape != self.action_shape:
                raise CollectionError(f"the expert returned an action of shape {action.shape}; the "
                                      f"{self.cfg.task} env expects {self.action_shape}")
            actions.append(action)
            step_action = self._driver_action(obs, info) if t < handover else perturbation(action)
            executed.append(step_action)
            obs, reward, terminated, truncated, info = env.step(step_action)
            rewards.append(float(reward))
            success = bool(info.get("success", False))
            if success or terminated or truncated:
                break
        if not success:
            return None, dict(info)
        ep_meta = dict(unwrapped.ep_meta()) if hasattr(unwrapped, "ep_meta") else {}
        ep_meta.setdefault("instruction", instruction)
        ep_meta["lang"] = ep_meta["instruction"]  # RoboCasa's key for the instruction
        for key in ("memory_variable", "memory_value"):
            if key not in ep_meta and key in info:
                ep_meta[key] = info[key]
        if self.driver is not None:  # the driver executed the first handover_step actions (all, if fewer)
            ep_meta["handover_step"] = handover
        model_file = unwrapped.model_xml() if hasattr(unwrapped, "model_xml") else ""
        record = EpisodeRecord(
            actions=np.stack(actions), states=np.stack(states),
            obs={k: np.stack(v) for k, v in frames.items()}, model_file=model_file,
            ep_meta=ep_meta, rewards=np.asarray(rewards, dtype=np.float32),
            executed_actions=np.stack(executed) if perturbation.active or self.driver is not None else None)
        return record, dict(info)

    def collect_episode(self, index: int, parts_dir: Path) -> dict[str, Any]:
        """Try seeds for episode ``index`` until the expert succeeds; write its part file."""
        cfg = self.cfg
        for attempt in range(cfg.max_attempts):
            seed = episode_seed(cfg.seed, index, attempt)
            t0 = time.perf_counter()
            record, _ = self.rollout(seed)
            if record is None:
                self.failed_attempts += 1
                continue
            record.ep_meta.update(task=cfg.task, variant=cfg.variant, episode_index=index, seed=seed,
                                  attempt=attempt, expert_noise=cfg.noise, success=True,
                                  **({"perturb": cfg.perturb, "perturb_steps": cfg.perturb_steps}
                                     if cfg.perturb > 0 else {}),
                                  **({"driver": cfg.driver, "driver_args": cfg.driver_args, "replan": cfg.replan}
                                     if cfg.driver else {}))
            write_episode_file(part_path(parts_dir, index), record, self.env_args,
                               {**cfg.settings(), "episode_index": index}, cfg.compression)
            return {"index": index, "seed": seed, "attempt": attempt,
                    "num_samples": record.num_samples, "seconds": time.perf_counter() - t0}
        raise CollectionError(
            f"the {cfg.task}-{cfg.variant} expert failed on {cfg.max_attempts} consecutive seeds for "
            f"episode {index} (collection seed {cfg.seed}); the expert or the task is probably broken "
            f"(check `remembench certify {cfg.task}`), or raise --max-attempts")


def part_path(parts_dir: Path, index: int) -> Path:
    return parts_dir / f"episode_{index:06d}.hdf5"


# ----------------------------------------------------------------------------- worker processes

def _die_with_parent(parent_pid: int) -> None:
    """Ask Linux to SIGKILL this worker when the collecting process dies (even by kill -9)."""
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
    if os.getppid() != parent_pid:  # parent died before prctl took effect
        os._exit(1)


def _worker_entry() -> None:
    """Body of a worker process (``python -c 'from remembench.collect import _worker_entry; ...'``).

    Protocol, one JSON object per line: the parent writes ``{"config", "parts_dir",
    "parent_pid"}`` then ``{"index": i}`` per episode to stdin and closes it when done; the worker
    answers ``{"done": summary}`` or ``{"error": text}`` on its original stdout. Anything the env
    prints to stdout is redirected to stderr so it cannot corrupt the protocol.
    """
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    hello = json.loads(sys.stdin.readline())
    parent_pid = int(hello["parent_pid"])
    _die_with_parent(parent_pid)
    runner = None
    try:
        runner = EpisodeRunner(CollectConfig(**hello["config"]))
        for line in sys.stdin:
            if os.getppid() != parent_pid:
                break
            index = int(json.loads(line)["index"])
            before = runner.failed_attempts
            done = runner.collect_episode(index, Path(hello["parts_dir"]))
            done["failed_attempts"] = runner.failed_attempts - before
            proto.write(json.dumps({"done": done}) + "\n")
    except BaseException as e:  # report everything; the parent decides
        with contextlib.suppress(OSError):
            proto.write(json.dumps({"error": f"{type(e).__name__}: {e}\n{traceback.format_exc()}"}) + "\n")
        raise SystemExit(1)
    finally:
        if runner is not None:
            runner.close()


class _Worker:
    """A worker subprocess and its pipes. Subprocesses (not multiprocessing) so that the
    caller's ``__main__`` is never re-imported: collect() works from scripts without a main
    guard, from stdin and from notebooks."""

    def __init__(self, cfg: CollectConfig, name: str):
        self.name = name
        env = dict(os.environ)
        # Let workers import what the caller can (e.g. factories on the caller's sys.path).
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from remembench.collect import _worker_entry; _worker_entry()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, text=True, bufsize=1)
        cfg_dict = {**asdict(cfg), "out": str(cfg.out)}
        self.send({"config": cfg_dict, "parts_dir": str(cfg.parts_dir), "parent_pid": os.getpid()})
        self.busy_with: int | None = None

    def send(self, message: dict) -> None:
        self.proc.stdin.write(json.dumps(message) + "\n")
        self.proc.stdin.flush()

    def assign(self, index: int) -> None:
        self.busy_with = index
        self.send({"index": index})

    def finish(self) -> None:
        with contextlib.suppress(OSError):
            self.proc.stdin.close()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)


# ----------------------------------------------------------------------------- the collection

@contextlib.contextmanager
def _collection_lock(out: Path, shared: bool = False):
    """Writers hold the lock exclusively for the whole collection; a run that only finds the file
    finished takes it shared, so several experiments can reuse one data folder at once."""
    lock_path = out.with_name(f".{out.name}.lock")
    if fcntl is None:  # pragma: no cover
        yield
        return
    with open(lock_path, "a+") as fh:
        try:
            fcntl.flock(fh.fileno(), (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CollectionError(f"another collection is writing or checking {out} (lock {lock_path} is "
                                  f"held); wait for it to finish or choose another --out") from None
        yield  # the lock file stays (unlinking it would let a waiting run lock a stale inode)


def _read_collection_settings(path: Path) -> tuple[dict, dict, dict[int, str]]:
    """(settings, env_args, {episode_index: demo group}) of a file written by this module."""
    with h5py.File(path, "r") as f:
        if "data" not in f or "remembench_collection" not in f["data"].attrs:
            raise CollectionError(f"{path} exists but was not written by `remembench collect`; "
                                  f"choose another --out or move the file away")
        data = f["data"]
        settings = json.loads(data.attrs["remembench_collection"])
        env_args = json.loads(data.attrs["env_args"])
        demos: dict[int, str] = {}
        for name in data:
            meta = json.loads(data[name].attrs["ep_meta"])
            demos[int(meta.get("episode_index", settings.get("episode_index", -1)))] = name
    settings.pop("episode_index", None)
    return settings, env_args, demos


def _check_settings(found: dict, cfg: CollectConfig, where: Path) -> None:
    wanted = cfg.settings()
    found = {**RESUME_DEFAULTS, **found}
    diff = {k: (found.get(k), wanted[k]) for k in wanted if found.get(k) != wanted[k]}
    if diff:
        detail = ", ".join(f"{k}: {a!r} there vs {b!r} now" for k, (a, b) in sorted(diff.items()))
        raise CollectionError(f"{where} was collected with other settings ({detail}); rerun with the "
                              f"same settings to resume, or choose another --out")


def _demo_layout(path: Path, demo: str) -> dict[str, tuple]:
    with h5py.File(path, "r") as f:
        g = f["data"][demo]
        layout = {"actions": g["actions"].shape[1:]}
        layout.update({f"obs/{k}": (g["obs"][k].shape[1:], g["obs"][k].dtype.str) for k in g["obs"]})
    return layout


def _check_consistent_layout(sources: list[tuple[Path, str]]) -> None:
    """Every episode must have the same keys and per-step shapes (metadata only: cheap).

    An env whose observation keys or image size change between episodes would otherwise
    produce a file that training rejects much later."""
    reference = _demo_layout(*sources[0])
    for i, (path, demo) in enumerate(sources[1:], start=1):
        layout = _demo_layout(path, demo)
        if layout != reference:
            keys = sorted(set(layout) ^ set(reference)) or sorted(
                k for k in layout if layout[k] != reference[k])
            key = keys[0]
            raise CollectionError(
                f"episode {i} ({path}) does not match episode 0 in key {key!r}: "
                f"{layout.get(key, 'missing')} vs {reference.get(key, 'missing')}; the env must give "
                f"the same observation keys and shapes in every episode (fix the env, then delete "
                f"that part file and rerun)")


class Collection:
    """One ``collect`` run: find what is already done, collect the rest, merge."""

    def __init__(self, cfg: CollectConfig):
        self.cfg = cfg
        self.env_args: dict[str, Any] | None = None

    def run(self) -> Path:
        cfg = self.cfg
        if cfg.env_factory is None:  # fail before any process starts, with the list of names
            import remembench

            tasks = remembench.available_tasks()
            if cfg.task not in tasks:
                raise CollectionError(f"unknown task {cfg.task!r}; available: {', '.join(tasks)}")
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        if cfg.out.exists():
            with _collection_lock(cfg.out, shared=True):  # finished: read it, write nothing
                if set(self._merged_episodes()) == set(range(cfg.episodes)) and not cfg.parts_dir.exists():
                    return cfg.out
        with _collection_lock(cfg.out):
            self._remove_stale_temporaries()
            merged = self._merged_episodes()
            parts = self._finished_parts()
            done = set(merged) | set(parts)
            missing = [i for i in range(cfg.episodes) if i not in done]
            if missing:
                self._collect(missing, already=cfg.episodes - len(missing))
                parts = self._finished_parts()
            if set(merged) == set(range(cfg.episodes)):
                self._remove_merged_parts()  # left over if killed right after the last merge
                return cfg.out
            sources = [(cfg.out, merged[i]) if i in merged else (part_path(cfg.parts_dir, i), "demo_0")
                       for i in range(cfg.episodes)]
            _check_consistent_layout(sources)
            merge_demo_sources(cfg.out, sources, self.env_args or {}, cfg.settings())
            self._remove_merged_parts()
        return cfg.out

    # -- state on disk
    def _remove_stale_temporaries(self) -> None:
        """Temporary files of killed runs (any pid); we hold the lock, so none is live."""
        pattern = re.compile(r"^\..*\.tmp-\d+$")
        for folder in (self.cfg.out.parent, self.cfg.parts_dir):
            if folder.is_dir():
                for p in folder.iterdir():
                    if pattern.match(p.name) and (folder == self.cfg.parts_dir
                                                  or p.name.startswith(f".{self.cfg.out.name}.tmp-")):
                        p.unlink(missing_ok=True)

    def _merged_episodes(self) -> dict[int, str]:
        out = self.cfg.out
        if not out.exists():
            return {}
        try:
            settings, env_args, demos = _read_collection_settings(out)
        except (OSError, KeyError, ValueError) as e:  # CollectionError (foreign file) passes through
            raise CollectionError(f"{out} is not a readable demonstration file ({e}); move it away and "
                                  f"rerun (finished episodes in {self.cfg.parts_dir} are kept)") from e
        _check_settings(settings, self.cfg, out)
        if len(demos) > self.cfg.episodes:
            raise CollectionError(f"{out} already holds {len(demos)} episodes, more than the "
                                  f"{self.cfg.episodes} asked for; use --episodes {len(demos)} or more, "
                                  f"or another --out")
        self.env_args = env_args
        return demos

    def _finished_parts(self) -> dict[int, Path]:
        found: dict[int, Path] = {}
        if not self.cfg.parts_dir.is_dir():
            return found
        for p in sorted(self.cfg.parts_dir.iterdir()):
            m = PART_PATTERN.match(p.name)
            if not m:
                continue
            try:
                settings, env_args, _ = _read_collection_settings(p)
            except (OSError, KeyError, ValueError) as e:  # cannot happen with atomic writes, but disks fail
                print(f"remembench collect: removing unreadable part {p} ({e}); it will be recollected",
                      file=sys.stderr)
                p.unlink(missing_ok=True)
                continue
            _check_settings(settings, self.cfg, p)
            self.env_args = self.env_args or env_args
            found[int(m.group(1))] = p
        return found

    def _remove_merged_parts(self) -> None:
        parts_dir = self.cfg.parts_dir
        if not parts_dir.is_dir():
            return
        for p in parts_dir.iterdir():
            m = PART_PATTERN.match(p.name)
            if m and int(m.group(1)) < self.cfg.episodes:
                p.unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            parts_dir.rmdir()  # only if empty (parts of a larger, interrupted N are kept)

    # -- collecting
    def _progress(self, already: int):
        from tqdm import tqdm

        return tqdm(total=self.cfg.episodes, initial=already, unit="ep", disable=not self.cfg.progress,
                    desc=f"collect {self.cfg.task}-{self.cfg.variant}", dynamic_ncols=True)

    def _collect(self, missing: list[int], already: int) -> None:
        self.cfg.parts_dir.mkdir(parents=True, exist_ok=True)
        failures = 0
        with self._progress(already) as bar:
            if self.cfg.workers == 1 or len(missing) == 1:
                runner = EpisodeRunner(self.cfg)
                try:
                    self.env_args = self.env_args or runner.env_args
                    for index in missing:
                        before = runner.failed_attempts
                        runner.collect_episode(index, self.cfg.parts_dir)
                        failures += runner.failed_attempts - before
                        bar.set_postfix(failed_seeds=failures)
                        bar.update(1)
                finally:
                    runner.close()
                return
            for done in self._collect_in_workers(missing):
                failures += done["failed_attempts"]
                bar.set_postfix(failed_seeds=failures)
                bar.update(1)
        if self.env_args is None:
            self.env_args = self._finished_env_args()

    def _finished_env_args(self) -> dict[str, Any]:
        for p in self._finished_parts().values():
            return _read_collection_settings(p)[1]
        return {}

    def _collect_in_workers(self, missing: list[int]):
        """Yield each finished episode's summary as the worker subprocesses report them."""
        pending = list(reversed(missing))  # pop() hands out the lowest index first
        n_workers = min(self.cfg.workers, len(missing))
        workers = [_Worker(self.cfg, f"worker {w}") for w in range(n_workers)]
        sel = selectors.DefaultSelector()
        try:
            for w in workers:
                sel.register(w.proc.stdout, selectors.EVENT_READ, w)
                w.assign(pending.pop())
            remaining = len(missing)
            while remaining:
                for key, _ in sel.select(timeout=1.0):
                    w: _Worker = key.data
                    line = w.proc.stdout.readline()
                    if not line and w.busy_with is None:  # finished and closed, as asked
                        sel.unregister(w.proc.stdout)
                        continue
                    if not line:  # the worker exited without a report
                        code = w.proc.wait(timeout=10)
                        raise CollectionError(
                            f"collection {w.name} died with exit code {code} while on episode "
                            f"{w.busy_with} (killed, out of memory, or a crash in the simulator: see "
                            f"its messages above); finished episodes are kept in {self.cfg.parts_dir}: "
                            f"rerun the same command to resume")
                    message = json.loads(line)
                    if "error" in message:
                        raise CollectionError(
                            f"collection {w.name} failed on episode {w.busy_with}; finished episodes "
                            f"are kept in {self.cfg.parts_dir}, rerun to resume once fixed:\n"
                            f"{message['error']}")
                    remaining -= 1
                    if pending:
                        w.assign(pending.pop())
                    else:
                        w.busy_with = None
                        sel.unregister(w.proc.stdout)
                        w.finish()
                    yield message["done"]
            for w in workers:
                w.finish()
                w.proc.wait(timeout=60)
        finally:
            sel.close()
            for w in workers:
                w.finish()
                w.kill()
            for w in workers:
                w.proc.stdout.close()


def collect(task: str, episodes: int, out: str | Path, workers: int = 1, seed: int = 0,
            variant: str = "lite", **options: Any) -> Path:
    """Collect ``episodes`` successful expert demos of ``task`` into ``out``; resume if interrupted.

    ``options`` are the other :class:`CollectConfig` fields (camera_size, render, horizon,
    noise, perturb, perturb_steps, max_attempts, compression, env_factory, expert_factory, driver,
    driver_args, handover, replan, progress). Returns ``out``.
    """
    cfg = CollectConfig(task=task, episodes=episodes, out=Path(out), workers=workers, seed=seed,
                        variant=variant, **options)
    return Collection(cfg).run()


# ----------------------------------------------------------------------------- command line

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", help="task name, e.g. CookMeat (remembench.available_tasks() lists them)")
    parser.add_argument("--episodes", "-n", type=int, required=True, help="number of successful demos")
    parser.add_argument("--out", "-o", type=Path, required=True, help="output HDF5 file")
    parser.add_argument("--workers", "-w", type=int, default=1, help="expert processes (default 1)")
    parser.add_argument("--seed", "-s", type=int, default=0, help="collection seed (default 0)")
    parser.add_argument("--variant", default="lite", choices=("lite", "full"))
    parser.add_argument("--camera-size", type=int, default=128, help="square camera image side")
    parser.add_argument("--no-render", action="store_true", help="no images (low-dim observations only)")
    parser.add_argument("--horizon", type=int, default=None, help="override the task's episode length")
    parser.add_argument("--noise", type=float, default=0.0, help="expert action noise (recorded in the actions)")
    parser.add_argument("--perturb", type=float, default=0.0,
                        help="DART-style execution noise on the arm's translation (std, action units; "
                             "the recorded actions stay the expert's own); e.g. 0.15, as in the README's grid")
    parser.add_argument("--perturb-steps", type=float, default=10.0,
                        help="correlation time of --perturb in control steps (default 10)")
    parser.add_argument("--object-coords", action="store_true",
                        help="also record every object's agent-view pixel coordinates (privileged; for sam2act)")
    parser.add_argument("--max-attempts", type=int, default=20,
                        help="seeds tried per episode before giving up (default 20)")
    parser.add_argument("--compression", default="lzf", choices=("lzf", "gzip", "none"),
                        help="image compression (default lzf: fast)")
    parser.add_argument("--env-factory", default=None, metavar="MODULE:FUNC",
                        help="advanced: build envs with FUNC(task, variant, **options)")
    parser.add_argument("--expert-factory", default=None, metavar="MODULE:FUNC",
                        help="advanced: build experts with FUNC(env, noise, seed)")
    parser.add_argument("--driver", default=None, metavar="MODULE:FUNC",
                        help="DAgger-style collection: FUNC(env, DRIVER_ARGS) acts for the first part of each "
                             "episode, the expert labels every step and finishes it (`prism dagger` drives with a "
                             "trained policy)")
    parser.add_argument("--driver-args", default=None, help="the string passed to the driver factory")
    parser.add_argument("--handover", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                        help="with --driver: the expert takes over at a step drawn uniformly in [LO, HI] x the "
                             f"task horizon (default {DEFAULT_HANDOVER[0]} {DEFAULT_HANDOVER[1]})")
    parser.add_argument("--replan", action="store_true",
                        help="with --driver: at the handover the expert re-plans from the scene (skips what the "
                             "driver did) instead of continuing its own plan; train with "
                             "data.supervise_from_handover=true")
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        t0 = time.perf_counter()
        out = collect(args.task, args.episodes, args.out, workers=args.workers, seed=args.seed,
                      variant=args.variant, camera_size=args.camera_size, render=not args.no_render,
                      horizon=args.horizon, noise=args.noise, perturb=args.perturb,
                      perturb_steps=args.perturb_steps, object_coords=args.object_coords,
                      max_attempts=args.max_attempts,
                      compression=None if args.compression == "none" else args.compression,
                      env_factory=args.env_factory, expert_factory=args.expert_factory,
                      driver=args.driver, driver_args=args.driver_args,
                      handover=tuple(args.handover) if args.handover else None, replan=args.replan,
                      progress=not args.quiet)
    except CollectionError as e:
        print(f"remembench collect: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("remembench collect: interrupted; finished episodes are kept, rerun the same command "
              "to resume", file=sys.stderr)
        return 130
    if not args.quiet:
        print(f"{args.episodes} demos of {args.task}-{args.variant} in {out} "
              f"({time.perf_counter() - t0:.1f} s)")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="remembench collect", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
