"""Behavior-cloning training of any registered policy from a config file.

    prism train configs/tiny_cpu.yaml train.lr=1e-3 model.memory_steps=32
    torchrun --nproc_per_node=2 -m prism.train configs/tiny_cpu.yaml      # DDP (gloo on CPU, nccl on CUDA)

AdamW with linear warm-up and cosine decay, gradient clipping, the paper's augmentations
(proprio noise; brightness/contrast on pixels only), optional EMA, bf16 autocast + TF32 on
CUDA. The run folder ``<output_dir>/<name>/`` holds ``config.yaml`` (the resolved config),
``checkpoints/step_<N>/`` + ``checkpoints/last``, ``tensorboard/``, ``metrics.jsonl`` and the
final ``policy/`` that ``prism.load_policy`` opens (EMA weights when EMA is on).
``data.val_demos=K`` holds K demonstrations out: a validation loss every ``train.val_every``
steps, and ``policy_best_val/`` with the lowest one (``prism.training.validation``).

Running the same command again resumes from ``checkpoints/last``: the data order is a
function of (seed, epoch), and the checkpoint carries the optimiser, the sampler position and
every RNG state, so a killed run finishes with the same weights as an uninterrupted one
(bit-exact on CPU with one thread and ``data.num_workers=0``).

Python: ``prism.train.train(RunConfig.load("configs/quickstart.yaml")) -> Path`` (the policy folder).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import importlib
import json
import math
import os
import random
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader

from .config import ConfigError
from .data.features import open_demo_file
from .run_config import LAYOUT_FIELDS, DataConfig, RunConfig
from .training import checkpoint as ckpt
from .training.augment import augment_batch
from .training.distributed import (DistInfo, all_gather_objects, all_reduce_sum, barrier, init_distributed,
                                   resolve_device, shutdown)
from .training.ema import EMA
from .training.optim import build_adamw, lr_factor, set_lr
from .training.sampler import EpochBatches, ResumableBatchSampler
from .training.validation import held_out_demos, supervised_timesteps, validation_metrics

# Fields that may change between a run and its resumption without changing the result.
RESUMABLE_CHANGES = ("output_dir", "data.num_workers", "train.log_every", "train.checkpoint_every",
                     "train.keep_checkpoints", "train.tensorboard", "train.progress", "train.device",
                     "train.threads", "train.val_every")
# What the dataset must say about the observation layout (HistoryDataset.policy_overrides()).
DATA_LAYOUT_KEYS = ("state_dim", "action_dim", "cameras", "tokens_per_camera", "feature_dim", "image_size",
                    "num_objects", "memory_classes")


# ---------------------------------------------------------------------- data --------------
def build_dataset(cfg: RunConfig, memory_steps: int, chunk_size: int, text_dim: int,
                  demos: list[str] | list[list[str]] | None = None):
    """Call ``data.dataset`` ('module:callable') with the data section's arguments (and ``demos``,
    the demo keys to read, when a validation split asks for it: with ``data.extra_paths``, one list
    per file, in :func:`data_paths` order)."""
    module_name, _, attr = cfg.data.dataset.partition(":")
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as e:
        raise ConfigError(f"data.dataset {cfg.data.dataset!r} cannot be imported ({e}); give 'module:callable'") from e
    if not cfg.data.path:
        raise ConfigError("data.path is empty: set it to the demonstration file (e.g. data.path=data/demos.hdf5)")
    if cfg.data.dataset.startswith("prism."):
        check_data_files(cfg)
    kwargs = cfg.data.dataset_kwargs(memory_steps, chunk_size, text_dim)
    if not cfg.data.extra_paths:
        return _call_dataset(cfg, factory, cfg.data.path, kwargs, demos)
    from .data.multitask import MultiFileDataset  # one policy for several files

    paths = list(data_paths(cfg).values())
    per_file = demos if demos is not None else [None] * len(paths)
    datasets = [_call_dataset(cfg, factory, p, kwargs, d) for p, d in zip(paths, per_file)]  # errors as for one file
    try:
        return MultiFileDataset(datasets, paths, sampling=cfg.data.file_sampling,
                                instruction_std=cfg.data.instruction_std)
    except ValueError as e:  # the files disagree: a configuration the run cannot train
        raise ConfigError(str(e)) from e


def _call_dataset(cfg: RunConfig, factory, path: str, kwargs: dict, demos: list[str] | None):
    if demos is None:
        return factory(path, **kwargs)
    try:
        return factory(path, **kwargs, demos=demos)
    except TypeError as e:
        if "demos" not in str(e):
            raise
        raise ConfigError(f"data.val_demos and data.max_demos need a dataset that reads a subset of demonstrations: "
                          f"{cfg.data.dataset} does not take demos=[...] ({e}); leave both unset") from e


def check_data_files(cfg: RunConfig) -> None:
    """Every demonstration file of the run exists (named by the field that gives it)."""
    for name, path in data_paths(cfg).items():
        if not Path(path).exists():
            raise FileNotFoundError(f"{name} {path!r} does not exist")


def data_paths(cfg: RunConfig) -> dict[str, str]:
    """The demonstration files of a run, by the field that names them."""
    return {"data.path": cfg.data.path, **{f"data.extra_paths[{i}]": p for i, p in enumerate(cfg.data.extra_paths)}}


def demo_selection(cfg: RunConfig, path: str | None = None) -> tuple[list[str], list[str]]:
    """(training demo keys, held-out demo keys) of ``path`` (default ``data.path``; with
    ``data.extra_paths`` each file is chosen from alike): its first ``data.max_demos``
    demonstrations (all when None), ``data.val_demos`` of them held out."""
    path = cfg.data.path if path is None else path
    asked = [f"data.max_demos={cfg.data.max_demos}"] if cfg.data.max_demos else []
    asked += [f"data.val_demos={cfg.data.val_demos}"] if cfg.data.val_demos else []
    try:
        with open_demo_file(path) as f:
            keys = list(f.demo_keys)
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(f"{' and '.join(asked)} choose demonstrations of each data file, "
                          f"but {path!r} cannot be read as a demonstration file ({e})") from e
    if cfg.data.max_demos is not None:
        if cfg.data.max_demos > len(keys):
            raise ConfigError(f"data.max_demos={cfg.data.max_demos} but {path} holds {len(keys)} "
                              "demonstrations: collect more (remembench collect --episodes N extends the file) "
                              "or lower data.max_demos")
        keys = keys[:cfg.data.max_demos]
    try:
        held = held_out_demos(keys, cfg.data.val_demos) if cfg.data.val_demos else []
    except ValueError as e:
        raise ConfigError(f"{path}: {e}") from e
    chosen = set(held)
    return [k for k in keys if k not in chosen], held


def observation_adapter_settings(dataset) -> dict | None:
    """JSON settings of the dataset's observation adapter (saved next to the policy for the evaluator)."""
    adapter = getattr(dataset, "observation_adapter", None)
    if callable(adapter):
        adapter = adapter()
    if adapter is None:
        return None
    if isinstance(adapter, Mapping):
        return dict(adapter)
    for method in ("to_dict", "to_json_dict", "settings"):
        fn = getattr(adapter, method, None)
        if callable(fn):
            return dict(fn())
    if callable(getattr(adapter, "to_json", None)):
        return json.loads(adapter.to_json())
    if dataclasses.is_dataclass(adapter):
        return dataclasses.asdict(adapter)
    raise TypeError(f"cannot serialise the observation adapter {type(adapter).__name__}: give it to_dict()")


TRAINING_DATA_FILE = "training_data.json"
VALIDATION_FILE = "validation.json"   # in a policy folder: its validation loss and the held-out demos
BEST_POLICY = "policy_best_val"       # the run's policy with the lowest validation loss (data.val_demos)


def training_data_info(cfg: RunConfig) -> dict[str, Any]:
    """What the evaluator must know about the training data: memory stride, task names and the camera
    image size the demonstrations were rendered at (the evaluator renders at the same size)."""
    info: dict[str, Any] = {"dataset": cfg.data.path, "memory_stride": cfg.data.memory_stride, "tasks": []}
    paths = list(data_paths(cfg).values())
    if cfg.data.extra_paths:
        info["datasets"] = paths
    tasks, sizes = [], {}
    for path in map(Path, paths):
        task, size = _recorded_task(path)
        tasks.append(task)
        if size:
            sizes[str(path)] = size
    if len(set(sizes.values())) > 1:
        raise ConfigError(f"the demonstration files were rendered at different camera sizes {sizes}; the evaluator "
                          "renders at one: collect them alike (remembench collect --camera-size)")
    if None not in tasks:  # a file that does not say its task: no task restriction recorded
        info["tasks"] = list(dict.fromkeys(tasks))
    if sizes:
        info["camera_size"] = next(iter(sizes.values()))
    return info


def _recorded_task(path: Path) -> tuple[str | None, int | None]:
    """(task name, camera image side) a ReMemBench demonstration file records, (None, None) otherwise."""
    if not (path.is_file() and path.suffix in (".hdf5", ".h5")):
        return None, None
    from .data.hdf5 import DemoFile

    try:
        with DemoFile(path) as f:
            env_kwargs = f.env_args.get("env_kwargs") or {}
    except Exception:  # a foreign file without env_args
        return None, None
    task = env_kwargs.get("task")
    size = env_kwargs.get("camera_size") if env_kwargs.get("render", True) else None
    return (str(task) if task else None), (int(size) if size else None)


def _batch_to(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, Tensor) else v) for k, v in batch.items()}


# ---------------------------------------------------------------------- policy config -----
def resolve_window(cfg: RunConfig) -> tuple[int, int, int, int]:
    """(policy memory budget n, window length T, chunk size H, text_dim) before the data is read."""
    from .policies.registry import policy_spec

    spec = policy_spec(cfg.model.policy)
    defaults = {f.name: f.default for f in dataclasses.fields(spec.config_class)}
    ov = cfg.model.overrides

    def pick(name: str, data_value: int | None) -> int:
        if name in ov:
            if data_value is not None and name != "memory_steps" and data_value != ov[name]:
                raise ConfigError(f"model.{name}={ov[name]} and data.{name}={data_value} disagree; set one of them")
            return ov[name]
        if name in spec.defaults:
            return spec.defaults[name]
        return data_value if data_value is not None else defaults[name]

    memory = pick("memory_steps", cfg.data.memory_steps)
    window = cfg.data.memory_steps or memory
    return memory, window, pick("chunk_size", cfg.data.chunk_size), pick("text_dim", cfg.data.text_dim)


def data_layout(dataset, chunk_size: int, text_dim: int) -> dict[str, Any]:
    if not callable(getattr(dataset, "policy_overrides", None)):
        raise TypeError(f"{type(dataset).__name__} has no policy_overrides(): a training dataset must say its "
                        f"observation layout ({', '.join(DATA_LAYOUT_KEYS)})")
    given = dict(dataset.policy_overrides())
    missing = [k for k in ("state_dim", "action_dim") if k not in given]
    if missing:
        raise TypeError(f"{type(dataset).__name__}.policy_overrides() lacks {missing}")
    if "chunk_size" in given and given["chunk_size"] != chunk_size:
        raise ConfigError(f"the dataset yields chunks of {given['chunk_size']} actions, the policy predicts "
                          f"{chunk_size}; set data.chunk_size and model.chunk_size alike")
    if "text_dim" in given and given["text_dim"] != text_dim:
        raise ConfigError(f"the dataset yields instruction embeddings of width {given['text_dim']}, the policy "
                          f"expects {text_dim}; set data.text_dim and model.text_dim alike")
    layout = {k: given[k] for k in DATA_LAYOUT_KEYS if k in given}
    if "cameras" in layout:
        layout["cameras"] = tuple(layout["cameras"])
    return layout


def coordinate_layout(policy: str, layout: dict[str, Any]) -> dict[str, Any]:
    """Object coordinates in the data go to policies that read them (config field num_objects) and are
    ignored by the rest; a policy that reads them fails here when the data has none."""
    from .policies.registry import reads_object_coords

    reads = reads_object_coords(policy)
    if reads and "num_objects" not in layout:
        raise ConfigError(f"{policy} reads per-object pixel coordinates (observation.object_coords) but the data has "
                          "none: collect it with `remembench collect ... --object-coords` (prism experiment does so "
                          "when a policy in the grid needs them)")
    return layout if reads else {k: v for k, v in layout.items() if k != "num_objects"}


def check_visual_inputs(features: bool, vision_encoder: str | None, policy: str,
                        encoder_id: str | None = None) -> None:
    """The one features-vs-pixels rule: cached features need a policy without a vision encoder, pixels
    need one. ``prism experiment`` checks it on the recipe before collecting, ``prism train`` on the
    dataset's layout before training."""
    if features and vision_encoder is not None:
        raise ConfigError(f"data.encoder_id={encoder_id} gives cached features, but model.vision_encoder="
                          f"{vision_encoder!r} encodes pixels itself: set data.encoder_id=null (prism experiment: "
                          "drop --encoder) or drop model.vision_encoder")
    if not features and vision_encoder is None:
        raise ConfigError(f"data.encoder_id is null, so the data are pixels, but {policy} reads cached features: "
                          "set data.encoder_id (e.g. patch4; prism experiment: --encoder patch4) or "
                          "model.vision_encoder=cnn (e.g. the lite_switches_cnn recipe)")


def layout_mismatch(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    out = []
    for key in LAYOUT_FIELDS:
        a, b = saved.get(key), current.get(key)
        if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
            a, b = list(a or []), list(b or [])
        if key in saved and a != b:
            out.append(f"{key}: checkpoint {a!r}, this run {b!r}")
    return out


def flatten_config(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A run config as dotted keys (``train.augment.brightness``); the model section one level deep."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and k != "model":
            out.update(flatten_config(v, key + "."))
        elif isinstance(v, Mapping):
            out.update({f"{key}.{kk}": vv for kk, vv in v.items()})
        else:
            out[key] = v
    return out


def config_changes(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """Dotted keys whose values differ (ignoring the ones that do not change the result)."""
    a, b = flatten_config(saved), flatten_config(current)
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k) and k not in RESUMABLE_CHANGES]


# ---------------------------------------------------------------------- trainer -----------
class Trainer:
    """Builds everything a run needs (no files written until :meth:`fit`)."""

    def __init__(self, cfg: RunConfig, dataset=None, dist_info: DistInfo | None = None):
        self.cfg = cfg
        tc = cfg.train
        if tc.threads is not None:
            torch.set_num_threads(tc.threads)
        self.device = resolve_device(tc.device, int(os.environ.get("LOCAL_RANK", "0")))
        self.dist = dist_info if dist_info is not None else init_distributed(self.device)
        if self.device.type == "cuda":
            torch.set_float32_matmul_precision("high")  # TF32 matmuls for fp32 work (cuDNN convs use TF32 by default)

        from .policies.registry import make_policy

        self.memory_steps, self.window, chunk, text_dim = resolve_window(cfg)
        self.val_demos: list[str] = []
        self.val_dataset = None
        if (cfg.data.val_demos or cfg.data.max_demos) and dataset is not None:
            raise ConfigError("data.val_demos and data.max_demos choose demonstrations of data.path, but this run "
                              "was given a built dataset; choose them yourself or leave both unset")
        if cfg.data.val_demos or cfg.data.max_demos:
            check_data_files(cfg)
            paths = data_paths(cfg)
            picks = [demo_selection(cfg, path) for path in paths.values()]
            train_demos, held = [t for t, _ in picks], [h for _, h in picks]
            if not cfg.data.extra_paths:
                train_demos, held = train_demos[0], held[0]
                self.val_demos = list(held)
            else:  # demo keys repeat across files: name each held-out demo with its file
                self.val_demos = [f"{path}:{k}" for path, (_, h) in zip(paths.values(), picks) for k in h]
            self.dataset = build_dataset(cfg, self.window, chunk, text_dim, demos=train_demos)
            if self.val_demos:
                self.val_dataset = build_dataset(cfg, self.window, chunk, text_dim, demos=held)
        else:
            self.dataset = dataset if dataset is not None else build_dataset(cfg, self.window, chunk, text_dim)
        layout = data_layout(self.dataset, chunk, text_dim)
        layout = coordinate_layout(cfg.model.policy, layout)
        clash = [f"model.{k}={cfg.model.overrides[k]!r} but the dataset gives {v!r}"
                 for k, v in layout.items() if k in cfg.model.overrides
                 and _norm(cfg.model.overrides[k]) != _norm(v)]
        if clash:
            raise ConfigError("the model's observation layout disagrees with the data: " + "; ".join(clash)
                              + " (remove these model fields; they are read from the dataset)")
        self.policy_kwargs = {**layout, "memory_steps": self.memory_steps, "chunk_size": chunk, "text_dim": text_dim}
        self.adapter = observation_adapter_settings(self.dataset)
        self.training_data = training_data_info(cfg)
        if cfg.data.max_demos:
            self.training_data["demos"] = cfg.data.max_demos  # the first N of each file (demo_selection checked)
        if self.val_demos:
            self.training_data["validation_demos"] = list(self.val_demos)
            if len(self.val_dataset) < self.dist.world_size:
                raise ConfigError(f"the {len(self.val_demos)} held-out demos give {len(self.val_dataset)} windows, "
                                  f"fewer than the {self.dist.world_size} processes; raise data.val_demos")
        policy_cfg = cfg.model.policy_config(**self.policy_kwargs)
        if layout.get("cameras"):  # state-only data has nothing to encode
            check_visual_inputs("tokens_per_camera" in layout, policy_cfg.vision_encoder, cfg.model.policy,
                                cfg.data.encoder_id)

        torch.manual_seed(cfg.seed)  # identical initial weights on every rank
        self.policy = make_policy(cfg.model.policy, **{**self.policy_kwargs, **cfg.model.overrides})
        stats = getattr(self.dataset, "stats", None)
        if stats:
            self.policy.set_normalization(stats)
        if tc.init_from:
            self._init_from(Path(tc.init_from))
        self._freeze(tc.freeze)
        self.policy.to(self.device)
        self.model = self.policy
        if self.dist.enabled:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = DDP(self.policy, device_ids=ids, find_unused_parameters=tc.ddp_find_unused_parameters)

        self.optimizer = build_adamw(self.policy, tc.lr, tc.weight_decay, tc.betas, tc.eps,
                                     fused=self.device.type == "cuda")
        self.ema = EMA(self.policy, tc.ema_decay) if tc.ema_decay else None
        self.sampler = ResumableBatchSampler(len(self.dataset), tc.batch_size, cfg.seed, self.dist.rank,
                                             self.dist.world_size, tc.grad_accum)
        self.steps_per_epoch = self.sampler.batches_per_epoch
        self.total_steps = tc.max_steps or tc.epochs * self.steps_per_epoch
        self.warmup_steps = tc.warmup_steps if tc.warmup_steps is not None else \
            int(round(tc.warmup_epochs * self.steps_per_epoch))
        self.state = ckpt.TrainerState(world_size=self.dist.world_size)
        # training randomness (dropout, augmentation) differs per rank, is seeded, and is checkpointed
        torch.manual_seed(cfg.seed * 7919 + 1 + self.dist.rank)
        np.random.seed((cfg.seed * 7919 + 1 + self.dist.rank) % 2**32)
        random.seed(cfg.seed * 7919 + 1 + self.dist.rank)
        self.augment_gen = torch.Generator().manual_seed(cfg.seed * 7919 + 2 + self.dist.rank)
        self.autocast = (torch.autocast(self.device.type, dtype=torch.bfloat16) if tc.precision == "bf16"
                         else contextlib.nullcontext())

    # ------------------------------------------------------------------ set-up helpers -----
    def _init_from(self, path: Path) -> None:
        """Start from trained weights (and their normalisation): a policy folder, a checkpoint
        step folder or a run folder."""
        from .policies.registry import load_policy

        if not (path / "config.json").is_file() and (path / "policy" / "config.json").is_file():
            path = path / "policy"
        source = load_policy(path)
        problems = layout_mismatch(source.config.to_dict(), self.policy.config.to_dict())
        if problems:
            raise ckpt.CheckpointError(f"train.init_from {path} was trained for another observation layout: "
                                       + "; ".join(problems))
        if type(source) is not type(self.policy):
            raise ckpt.CheckpointError(f"train.init_from {path} holds a {source.name!r} policy, this run trains "
                                       f"{self.cfg.model.policy!r}")
        self.policy.load_state_dict(source.state_dict())

    def _freeze(self, prefixes: Iterable[str]) -> None:
        names = [n for n, _ in self.policy.named_parameters()]
        for prefix in prefixes:
            hit = [n for n in names if n == prefix or n.startswith(prefix + ".")]
            if not hit:
                tops = sorted({n.split(".")[0] for n in names})
                raise ConfigError(f"train.freeze: {prefix!r} matches no parameter; top-level modules: {tops}")
            for n, p in self.policy.named_parameters():
                if n in hit:
                    p.requires_grad_(False)

    # ------------------------------------------------------------------ one step -----------
    def compute_gradients(self, micro_batches: list[Mapping[str, Any]]) -> tuple[dict[str, float], int]:
        """Forward/backward over this rank's micro-batches of one optimizer step; DDP averages
        gradients over ranks on the last one. Returns (mean metrics, supervised timesteps)."""
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        sums: dict[str, float] = {}
        steps = 0
        n = len(micro_batches)
        for i, micro in enumerate(micro_batches):
            batch = augment_batch(_batch_to(micro, self.device), self.cfg.train.augment, self.augment_gen)
            steps += supervised_timesteps(batch)
            sync = i == n - 1 or not self.dist.enabled
            ctx = contextlib.nullcontext() if sync else self.model.no_sync()
            with ctx:
                with self.autocast:
                    loss, metrics = self.model(batch)
                (loss / n).backward()
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + float(v) / n
        return sums, steps

    def optimizer_step(self, step: int) -> tuple[float, float]:
        """Clip, set the scheduled lr, step, update the EMA. Returns (grad norm, lr)."""
        tc = self.cfg.train
        params = [p for p in self.policy.parameters() if p.requires_grad]
        if tc.grad_clip is not None:
            norm = float(torch.nn.utils.clip_grad_norm_(params, tc.grad_clip))
        else:
            norm = float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params if p.grad is not None])))
        lr = tc.lr * lr_factor(step, self.total_steps, self.warmup_steps, tc.min_lr_ratio)
        set_lr(self.optimizer, lr)
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update(self.policy)
        return norm, lr

    def train_step(self, micro_batches: list[Mapping[str, Any]], step: int) -> tuple[dict[str, float], int]:
        metrics, steps = self.compute_gradients(micro_batches)
        if not all(math.isfinite(v) for v in metrics.values()):
            raise FloatingPointError(f"non-finite training metrics at step {step}: {metrics}; lower train.lr "
                                     "or check the data for NaN/inf")
        metrics["grad_norm"], metrics["lr"] = self.optimizer_step(step)
        return metrics, steps

    # ------------------------------------------------------------------ data ---------------
    def _loader(self, epoch: int, start: int) -> DataLoader:
        # A dedicated generator: DataLoader would otherwise draw its base seed from the global
        # RNG, which a resumed run would consume at a different point.
        gen = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + epoch * 1009 + start * 7 + self.dist.rank)
        nw = self.cfg.data.num_workers
        return DataLoader(self.dataset, batch_sampler=EpochBatches(self.sampler, epoch, start), num_workers=nw,
                          pin_memory=self.device.type == "cuda", generator=gen,
                          persistent_workers=False, prefetch_factor=2 if nw > 0 else None)

    # ------------------------------------------------------------------ checkpoints --------
    def save(self, folder: Path) -> None:
        rng = all_gather_objects(self.dist, ckpt.capture_rng(self.augment_gen))
        if self.dist.is_main:
            ckpt.save_checkpoint(folder, self.policy, self.optimizer, self.state, rng, self.ema, self.adapter,
                                 keep=self.cfg.train.keep_checkpoints)
        barrier(self.dist)

    def check_compatible(self, path: Path) -> None:
        """Raise CheckpointError if the checkpoint's policy does not fit this run's data and policy."""
        cfg_file = path / "policy" / "config.json"
        if not cfg_file.is_file():
            raise ckpt.CheckpointError(f"checkpoint {path} has no policy/config.json; it is incomplete")
        try:
            saved = json.loads(cfg_file.read_text())
        except json.JSONDecodeError as e:
            raise ckpt.CheckpointError(f"{cfg_file} is not valid JSON ({e})") from e
        problems = layout_mismatch(saved.get("config", {}), self.policy.config.to_dict())
        if problems:
            raise ckpt.CheckpointError(f"checkpoint {path} was trained for another observation layout: "
                                       + "; ".join(problems) + "; train a new run (another name) for this data")
        if saved.get("policy") != self.policy.name:
            raise ckpt.CheckpointError(f"checkpoint {path} holds policy {saved.get('policy')!r}, this run trains "
                                       f"{self.policy.name!r}")
        adapter_file = path / "policy" / "observation_adapter.json"
        if self.adapter is not None and adapter_file.is_file():
            old = json.loads(adapter_file.read_text())
            if old != json.loads(json.dumps(self.adapter)):
                raise ckpt.CheckpointError(f"checkpoint {path} was trained with observation adapter {old}, "
                                           f"the dataset now gives {self.adapter}")

    def load(self, path: Path) -> None:
        self.check_compatible(path)
        meta, tensors = ckpt.read_checkpoint(path)
        self.policy.load_weights(path / "policy" / "model.safetensors")
        ckpt.restore_optimizer(self.optimizer, meta, tensors)
        if self.ema is not None:
            self.ema.load_state_dict(tensors, meta.get("ema_updates", 0))
        self.state = ckpt.TrainerState(step=meta["step"], epoch=meta["epoch"], batch_in_epoch=meta["batch_in_epoch"],
                                       world_size=self.dist.world_size, extra=meta.get("extra", {}))
        rng = ckpt.rank_rng(meta, tensors, self.dist.rank)
        if rng is not None and meta["world_size"] == self.dist.world_size:
            ckpt.restore_rng(rng, self.augment_gen)
        else:  # another world size: reproducible, though not the same stream as the original run
            torch.manual_seed(self.cfg.seed * 7919 + 1 + self.dist.rank + 104729 * self.state.step)
            self.augment_gen.manual_seed(self.cfg.seed * 7919 + 2 + self.dist.rank + 104729 * self.state.step)

    # ------------------------------------------------------------------ the loop -----------
    def fit(self, resume: bool = True, overwrite: bool = False) -> Path:
        """Train to the end (resuming from the run folder's last checkpoint); returns ``policy/``."""
        cfg, tc = self.cfg, self.cfg.train
        run_dir = cfg.run_dir
        ck_dir = run_dir / "checkpoints"
        if overwrite and self.dist.is_main and run_dir.exists():
            shutil.rmtree(run_dir)
        if self.dist.is_main and ck_dir.is_dir():
            for stale in ck_dir.glob(".tmp_step_*"):  # a save cut short by a kill
                shutil.rmtree(stale, ignore_errors=True)
        barrier(self.dist)
        last = ckpt.latest_checkpoint(ck_dir)
        if last is not None and not resume:
            raise ckpt.CheckpointError(f"{run_dir} already holds checkpoints; resume it, pick another name, "
                                       "or pass --overwrite to start over")
        if last is not None:
            self.check_compatible(last)  # the clearest error first: data for another layout
            saved_cfg = run_dir / "config.yaml"
            if saved_cfg.is_file():
                import yaml

                saved = yaml.safe_load(saved_cfg.read_text()) or {}
                try:  # fields added to the config since that run was started take their defaults
                    saved = RunConfig.from_dict(saved).to_dict()
                except (ConfigError, TypeError, ValueError):
                    pass
                changes = config_changes(saved, cfg.to_dict())
                if changes:
                    raise ConfigError(f"{run_dir} was started with another config; resuming would mix two runs. "
                                      f"Changed: {'; '.join(changes)}. Use another name or --overwrite")
            self.load(last)
        policy_dir = run_dir / "policy"
        if (last is not None and self.state.step >= self.total_steps and _is_policy_folder(policy_dir)
                and (run_dir / "config.yaml").is_file()):
            # finished before: leave its policy, config and run info as they are (an evaluation may be reading them)
            if self.dist.is_main:
                print(f"[prism train] {cfg.name}: already complete ({self.state.step}/{self.total_steps} steps) "
                      f"-> {policy_dir}", flush=True)
            barrier(self.dist)
            return policy_dir
        if self.dist.is_main:
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "config.yaml").write_text(cfg.to_yaml())
            self._write_run_info(run_dir)
            for line in self._data_notes():
                print(f"[prism train] {cfg.name}: {line}", flush=True)
        barrier(self.dist)
        log = _RunLog(run_dir, self.state.step, enabled=self.dist.is_main, tensorboard=tc.tensorboard)
        bar = None
        if self.dist.is_main and tc.progress:
            from tqdm import tqdm

            # to a log file (nohup, a batch job) too, at most twice a minute, so a long run shows its step
            bar = tqdm(total=self.total_steps, initial=self.state.step, desc=cfg.name, dynamic_ncols=True,
                       mininterval=0.1 if sys.stderr.isatty() else 30.0)
        stop = _StopOnSignal()
        start_step, t0 = self.state.step, time.perf_counter()
        window_sums: dict[str, float] = {}
        window_n, window_steps, window_t = 0, 0, time.perf_counter()
        total_timesteps, last_metrics = 0, {}
        val_every = tc.val_every or tc.checkpoint_every
        try:
            while self.state.step < self.total_steps:
                it = iter(self._loader(self.state.epoch, self.state.batch_in_epoch))
                while self.state.step < self.total_steps and self.state.batch_in_epoch < self.steps_per_epoch:
                    micro = [next(it) for _ in range(tc.grad_accum)]
                    metrics, steps = self.train_step(micro, self.state.step)
                    self.state.step += 1
                    self.state.batch_in_epoch += 1
                    if self.state.batch_in_epoch >= self.steps_per_epoch:
                        self.state.epoch, self.state.batch_in_epoch = self.state.epoch + 1, 0
                    for k, v in metrics.items():
                        window_sums[k] = window_sums.get(k, 0.0) + v
                    window_n += 1
                    window_steps += steps
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{metrics['loss']:.4f}", lr=f"{metrics['lr']:.2e}", refresh=False)
                    step = self.state.step
                    line: dict[str, float] = {}
                    if step % tc.log_every == 0 or step == self.total_steps:
                        last_metrics, ts = self._reduce_window(window_sums, window_n, window_steps)
                        total_timesteps += ts
                        dt = time.perf_counter() - window_t
                        last_metrics.update(epoch=self.state.epoch, timesteps_per_s=ts / max(dt, 1e-9))
                        line.update(last_metrics)
                        window_sums, window_n, window_steps, window_t = {}, 0, 0, time.perf_counter()
                    if self.val_dataset is not None and (step % val_every == 0 or step == self.total_steps):
                        val_t = time.perf_counter()
                        line.update(self._validate_and_keep_best(step, run_dir))
                        window_t += time.perf_counter() - val_t  # throughput counts training only
                    if line:
                        log.write(step, line)
                    saved = step % tc.checkpoint_every == 0 or step == self.total_steps
                    if saved:
                        self.save(ck_dir)
                    if stop.requested(self.dist, self.device):
                        if not saved:
                            self.save(ck_dir)
                        raise TrainingStopped(f"stopped by {stop.signal_name} at step {step}/{self.total_steps} "
                                              f"with a checkpoint; run the same command to resume")
                    if self.state.batch_in_epoch == 0:
                        break  # epoch done: a new loader for the next one
        finally:
            stop.uninstall()
            if bar is not None:
                bar.close()
            log.close()
        seconds = time.perf_counter() - t0
        if self.dist.is_main:
            self._save_final(policy_dir)
            done = self.state.step - start_step
            loss = last_metrics.get("loss", float("nan"))
            if done == 0:  # finished, but its policy folder was missing or cut short: written again
                print(f"[prism train] {cfg.name}: already complete ({self.state.step}/{self.total_steps} steps); "
                      f"policy folder written again -> {policy_dir}", flush=True)
            else:
                print(f"[prism train] {cfg.name}: {done} steps ({self.state.step}/{self.total_steps}) in {seconds:.1f} s, "
                      f"final loss {loss:.4f}, {total_timesteps / max(seconds, 1e-9):.0f} supervised timesteps/s "
                      f"-> {policy_dir}", flush=True)
            if "best_val_loss" in self.state.extra:
                extra = self.state.extra
                print(f"[prism train] {cfg.name}: validation loss on {len(self.val_demos)} held-out demos "
                      f"{extra['last_val']['val_loss']:.4f} at the end, lowest {extra['best_val_loss']:.4f} at step "
                      f"{extra['best_val_step']} -> {run_dir / BEST_POLICY}", flush=True)
        barrier(self.dist)
        return policy_dir

    def _reduce_window(self, sums: dict[str, float], n: int, steps: int) -> tuple[dict[str, float], int]:
        keys = sorted(sums)
        values = all_reduce_sum(self.dist, [sums[k] / max(n, 1) for k in keys] + [float(steps)], self.device)
        world = self.dist.world_size
        out = {k: v / world for k, v in zip(keys, values[:-1])}
        return out, int(values[-1])

    # ------------------------------------------------------------------ validation ---------
    @contextlib.contextmanager
    def deployed_weights(self):
        """The weights a saved policy holds: the EMA average when EMA is on, else the raw ones."""
        if self.ema is None:
            yield self.policy
            return
        raw = {k: v.detach().clone() for k, v in self.policy.state_dict().items()}
        self.ema.copy_to(self.policy)
        try:
            yield self.policy
        finally:
            self.policy.load_state_dict(raw)

    def validate(self) -> dict[str, float]:
        """Mean metrics of the deployed weights on the held-out demos (every rank), as ``val_<name>``."""
        with self.deployed_weights() as policy:
            sums, steps = validation_metrics(policy, self.val_dataset, self.sampler.micro_batch, self.device,
                                             self.autocast, self.dist.rank, self.dist.world_size,
                                             num_workers=self.cfg.data.num_workers)
        keys = sorted(sums)
        values = all_reduce_sum(self.dist, [sums[k] for k in keys] + [float(steps)], self.device)
        return {f"val_{k}": v / max(values[-1], 1.0) for k, v in zip(keys, values[:-1])}

    def _validate_and_keep_best(self, step: int, run_dir: Path) -> dict[str, float]:
        val = self.validate()
        extra = self.state.extra
        extra["last_val"] = {"step": step, **val}
        best = extra.get("best_val_loss")
        if best is None or val["val_loss"] < best:
            extra.update(best_val_loss=val["val_loss"], best_val_step=step)
            if self.dist.is_main:
                self._save_policy(run_dir / BEST_POLICY, validation={"step": step, **val})
            barrier(self.dist)
        return val

    def release_process_group(self) -> None:
        """Drop the DDP wrapper, then destroy the process group if this trainer created it.

        The wrapper's reducer holds the group: left alive, gloo's threads are torn down in interpreter
        finalisation instead, where they abort the process ("terminate called without an active
        exception", SIGABRT) in about one two-rank run in four. A group made by the caller is the
        caller's to destroy, after this."""
        if self.model is not self.policy:
            self.model = self.policy
            gc.collect()  # the wrapper sits in reference cycles; free it (and the group's last user) now
        shutdown(self.dist)

    # ------------------------------------------------------------------ the policy folders --
    def _save_final(self, policy_dir: Path) -> None:
        self._save_policy(policy_dir, validation=self.state.extra.get("last_val"))

    def _save_policy(self, policy_dir: Path, validation: Mapping[str, Any] | None = None) -> None:
        """The deployed weights as a policy folder ``prism.load_policy`` opens (written aside, then renamed)."""
        tmp = policy_dir.with_name(policy_dir.name + ".tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        with self.deployed_weights() as policy:
            policy.save_pretrained(tmp)
        if self.adapter is not None:
            (tmp / "observation_adapter.json").write_text(json.dumps(self.adapter, indent=2, sort_keys=True))
        (tmp / TRAINING_DATA_FILE).write_text(json.dumps(self.training_data, indent=2, sort_keys=True))
        if validation is not None:
            record = {**validation, "held_out_demos": list(self.val_demos), "dataset": self.cfg.data.path,
                      **({"datasets": list(data_paths(self.cfg).values())} if self.cfg.data.extra_paths else {})}
            (tmp / VALIDATION_FILE).write_text(json.dumps(record, indent=2, sort_keys=True))
        if policy_dir.exists():
            shutil.rmtree(policy_dir)
        tmp.rename(policy_dir)

    def _per_file_counts(self) -> tuple[dict[str, int], dict[str, int]] | None:
        """(windows, samples per epoch) of each file of a run on several files; None for one file."""
        if not callable(getattr(self.dataset, "samples_per_file", None)):
            return None
        return self.dataset.windows_per_file(), self.dataset.samples_per_file()

    def _data_notes(self) -> list[str]:
        """What a run on several files samples from each, and multi-file settings this run ignores."""
        data, notes, counts = self.cfg.data, [], self._per_file_counts()
        if counts:
            windows, samples = counts
            notes.append(f"{len(windows)} files, {len(self.dataset)} samples per epoch (data.file_sampling="
                         f"{data.file_sampling}): " + "; ".join(f"{Path(p).name} {samples[p]} from {windows[p]} windows"
                                                                for p in windows))
        if not data.extra_paths:
            for name in ("file_sampling", "instruction_std"):
                if getattr(data, name) != DataConfig.__dataclass_fields__[name].default:
                    notes.append(f"note: data.{name}={getattr(data, name)} does nothing with one file "
                                 "(it weighs several files given with data.extra_paths)")
        elif data.instruction_std != "pooled" and not getattr(self.policy.config, "normalize_language", False):
            notes.append(f"note: data.instruction_std={data.instruction_std} does nothing while "
                         "model.normalize_language is off (instructions are not standardised)")
        return notes

    def _write_run_info(self, run_dir: Path) -> None:
        info = {"policy": self.cfg.model.policy, "policy_config": self.policy.config.to_dict(),
                "parameters": self.policy.num_parameters(), "dataset_windows": len(self.dataset),
                "steps_per_epoch": self.steps_per_epoch, "total_steps": self.total_steps,
                "warmup_steps": self.warmup_steps, "window_steps": self.window, "world_size": self.dist.world_size,
                "device": str(self.device), "torch": torch.__version__, "observation_adapter": self.adapter,
                "validation_demos": list(self.val_demos),
                "validation_windows": len(self.val_dataset) if self.val_dataset is not None else 0}
        counts = self._per_file_counts()
        if counts:  # several files: what each one gives
            info["windows_per_file"], info["samples_per_file"] = counts
        (run_dir / "run_info.json").write_text(json.dumps(info, indent=2, sort_keys=True, default=str))


def _is_policy_folder(path: Path) -> bool:
    """A policy folder a finished save left (written aside and renamed, so present means whole)."""
    return (path / "config.json").is_file() and (path / "model.safetensors").is_file()


class TrainingStopped(RuntimeError):
    """SIGTERM/SIGINT asked the run to stop; it saved a checkpoint at the step it had reached."""


class _StopOnSignal:
    """The first SIGTERM (cluster pre-emption) or Ctrl-C stops the run at the end of the current
    step, after a checkpoint; a second Ctrl-C interrupts at once. Every rank agrees on stopping
    (one tiny all-reduce per step under DDP), so no rank waits in a collective forever."""

    def __init__(self):
        import signal
        import threading

        self.signal_name, self._flag, self._old = "", False, {}
        if threading.current_thread() is not threading.main_thread():
            return  # signal handlers can only be set from the main thread
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        import signal

        if self._flag and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self._flag, self.signal_name = True, signal.Signals(signum).name

    def requested(self, info: DistInfo, device: torch.device) -> bool:
        if not info.enabled:
            return self._flag
        flag = all_reduce_sum(info, [1.0 if self._flag else 0.0], device)[0] > 0
        if flag and not self.signal_name:
            self.signal_name = "another rank's signal"
        return flag

    def uninstall(self) -> None:
        import signal

        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old = {}


class _RunLog:
    """metrics.jsonl (+ tensorboard) on the main rank. On resume, lines past the resumed step
    (written after the checkpoint by the interrupted run) are dropped."""

    def __init__(self, run_dir: Path, resume_step: int, enabled: bool, tensorboard: bool):
        self.enabled, self.writer, self.file = enabled, None, None
        if not enabled:
            return
        path = run_dir / "metrics.jsonl"
        if path.exists():
            kept = [ln for ln in path.read_text().splitlines() if ln.strip() and _line_step(ln) <= resume_step]
            path.write_text("".join(ln + "\n" for ln in kept))
        self.file = path.open("a")
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(run_dir / "tensorboard"), purge_step=resume_step or None)
            except ImportError:
                print("[prism train] tensorboard is not installed; logging to metrics.jsonl only", file=sys.stderr)

    def write(self, step: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        self.file.write(json.dumps({"step": step, **metrics}) + "\n")
        self.file.flush()
        if self.writer is not None:
            for k, v in metrics.items():
                tag = f"val/{k[4:]}" if k.startswith("val_") else f"train/{k}"
                self.writer.add_scalar(tag, v, step)

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
        if self.writer is not None:
            self.writer.close()


def _line_step(line: str) -> int:
    try:
        return int(json.loads(line).get("step", 0))
    except (json.JSONDecodeError, AttributeError, ValueError):
        return 1 << 62


def _norm(v: Any) -> Any:
    return list(v) if isinstance(v, (list, tuple)) else v


# ---------------------------------------------------------------------- public API --------
def train(run_config: RunConfig, *, dataset=None, resume: bool = True, overwrite: bool = False) -> Path:
    """Train (or resume) the run ``run_config`` describes; returns the final policy folder.

    ``dataset``: an already-built dataset to use instead of ``data.dataset`` (same interface:
    map-style items of policy-batch keys, ``.stats``, ``.policy_overrides()``)."""
    trainer = Trainer(run_config, dataset=dataset)
    try:
        return trainer.fit(resume=resume, overwrite=overwrite)
    finally:
        trainer.release_process_group()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="run config YAML (see configs/; a file may start from another with base: FILE)")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="dotted overrides, e.g. train.lr=1e-3 model.memory_steps=32 name=my_run")
    parser.add_argument("--overwrite", action="store_true", help="delete the run folder first and start over")
    parser.add_argument("--no-resume", action="store_true",
                        help="refuse to continue a run folder that holds checkpoints (default: resume it)")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config and exit")


def run(args: argparse.Namespace) -> int:
    code = _run(args)
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        # A torchrun rank ends here, its process group destroyed and every file written and closed.
        # train() frees the DDP wrapper before destroying the group (Trainer.release_process_group);
        # skipping interpreter finalisation as well keeps any other torch.distributed C++ thread from
        # being torn down during static destruction, where it aborts the process with SIGABRT.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _run(args: argparse.Namespace) -> int:
    try:
        cfg = RunConfig.load(args.config, args.overrides)
    except (ConfigError, FileNotFoundError) as e:
        print(f"prism train: {e}", file=sys.stderr)
        return 2
    if args.print_config:
        print(cfg.to_yaml(), end="")
        return 0
    try:
        train(cfg, resume=not args.no_resume, overwrite=args.overwrite)
    except (ConfigError, ckpt.CheckpointError, FileNotFoundError) as e:
        print(f"prism train: {e}", file=sys.stderr)
        return 2
    except TrainingStopped as e:
        print(f"prism train: {e}", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"\nprism train: interrupted; run the same command to resume from {cfg.run_dir / 'checkpoints'}",
              file=sys.stderr)
        return 130
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="prism train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
