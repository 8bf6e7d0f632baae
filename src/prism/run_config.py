"""Typed configuration of one training run: ``model``, ``data`` and ``train`` sections.

A run config is a YAML file (see ``configs/``)::

    name: tiny                  # run folder: <output_dir>/<name>/
    output_dir: runs
    seed: 0
    model:                      # policy name + any field of that policy's config
      policy: prism
      d_model: 64
    data:                       # arguments of the dataset (prism.data.sampler.HistoryDataset)
      path: data/demos.hdf5
    train:                      # optimiser, schedule, augmentation, logging, checkpoints
      lr: 5.0e-4

A file may build on another: ``base: quickstart.yaml`` (beside it) starts from that file and lays
this one's fields over it, section by section (see ``configs/lite.yaml``). A run saves the result,
resolved, as its ``config.yaml``.

Every section is a dataclass validated in ``__post_init__``; unknown fields are rejected by
their dotted name before any work starts. Command-line overrides use the same dotted names:
``train.lr=1e-3 model.memory_steps=32``. Values are parsed as YAML and then coerced to the
field's declared type (so ``1e-3``, which YAML 1.1 reads as a string, becomes a float).

Observation-layout fields of the policy (state_dim, action_dim, cameras, tokens_per_camera,
feature_dim) come from the dataset; setting them in ``model`` is allowed only if they agree.
Memory budget and window: ``model.memory_steps`` is the policy's budget n; ``data.memory_steps``
is the window length T of a training sample (None: the same as n). The policy's n is, in
order: ``model.memory_steps``, the registered policy's default (``prism-nomem`` has n=1),
``data.memory_steps``, the policy config default.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

import yaml

from .config import ConfigError
from .encoders.ids import EncoderIdError, encoder_kind

PRECISIONS = ("fp32", "bf16")
DEVICES = ("auto", "cpu", "cuda")
FILE_SAMPLING_MODES = ("windows", "files")  # data.file_sampling (prism.data.multitask)
INSTRUCTION_STD_MODES = ("pooled", "within_file")  # data.instruction_std
DEFAULT_DATASET = "prism.data.sampler:HistoryDataset"
# Policy fields fixed by the data: a checkpoint that disagrees on these cannot be trained on it.
LAYOUT_FIELDS = ("state_dim", "action_dim", "cameras", "tokens_per_camera", "feature_dim", "text_dim",
                 "chunk_size", "vision_encoder", "image_size")


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


def _positive_int(section: str, name: str, value: Any, allow_none: bool = False) -> None:
    if allow_none and value is None:
        return
    _check(isinstance(value, int) and not isinstance(value, bool) and value >= 1,
           f"{section}.{name} must be a positive integer{' or null' if allow_none else ''}, got {value!r}")


@dataclass
class ModelConfig:
    """``policy``: a registered name (``prism policies`` lists them); ``overrides``: fields of that
    policy's config. In YAML the overrides sit next to ``policy`` (``model: {policy: prism, d_model: 64}``)."""

    policy: str = "prism"
    overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from .policies.registry import available_policies, policy_spec

        _check(isinstance(self.policy, str), f"model.policy must be a policy name, got {self.policy!r}")
        if self.policy not in available_policies():
            close = difflib.get_close_matches(self.policy, available_policies(), n=3)
            raise ConfigError(f"model.policy {self.policy!r} is not a registered policy"
                              + (f" (did you mean {' or '.join(map(repr, close))}?)" if close else "")
                              + f"; available: {', '.join(available_policies())}")
        cls = policy_spec(self.policy).config_class
        hints = typing.get_type_hints(cls)
        known = {f.name for f in fields(cls)}
        clean = {}
        for key, value in dict(self.overrides).items():
            if key not in known:
                raise ConfigError(_unknown_msg(f"model.{key}", key, known, f"fields of policy {self.policy!r}"))
            clean[key] = _coerce(value, hints[key], f"model.{key}")
        self.overrides = clean
        self.policy_config()  # values validated now, before any data is read

    def policy_config(self, **data_fields: Any):
        """The policy config: registry defaults < data-derived fields < ``overrides``."""
        from .policies.registry import make_config

        return make_config(self.policy, **{**data_fields, **self.overrides})

    def to_dict(self) -> dict[str, Any]:
        return {"policy": self.policy, **{k: _plain(v) for k, v in self.overrides.items()}}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ModelConfig":
        data = dict(data)
        policy = data.pop("policy", "prism")
        if "overrides" in data and isinstance(data["overrides"], Mapping):
            data.update(data.pop("overrides"))
        return cls(policy=policy, overrides=data)


@dataclass
class DataConfig:
    """How training windows are read. ``dataset`` is ``module:callable`` called as
    ``callable(path, encoder_id=..., memory_steps=..., ...)``; the default is prism's HDF5
    history sampler. ``memory_steps`` / ``chunk_size`` / ``text_dim`` None: follow the model.
    With ``val_demos`` > 0 it is called twice instead, with ``demos=[demo keys]`` (the training and
    the held-out demos of the HDF5 file at ``path``); with ``max_demos`` set, with the first
    ``max_demos`` demo keys (less the held-out ones); with ``extra_paths``, of each file alike."""

    path: str = ""
    # more demonstration files trained on together with data.path, read with the same settings: one
    # policy for several tasks (each demo's instruction names its task). Same observation layout in all
    extra_paths: tuple[str, ...] = ()
    # with extra_paths: "windows" samples uniformly over every file's windows (a file of more or longer
    # demos weighs more); "files" gives each file as many samples as the largest (its windows repeated evenly)
    file_sampling: str = "windows"
    # with extra_paths and model.normalize_language: the instruction std is the spread over every file's
    # instructions ("pooled") or within each file, pooled over files ("within_file": the differences
    # within a task keep the scale they have when the task is trained alone)
    instruction_std: str = "pooled"
    dataset: str = DEFAULT_DATASET
    encoder_id: str | None = None
    memory_steps: int | None = None
    memory_stride: int = 1
    chunk_size: int | None = None
    state_keys: tuple[str, ...] | None = None
    cameras: tuple[str, ...] | None = None
    text_dim: int | None = None
    # instruction embedding: "minilm", "hash" or "auto" (MiniLM if installed); None: the process
    # default PRISM_TEXT_ENCODER (unset: auto). See prism.encoders.text
    text_encoder: str | None = None
    in_memory: bool = False
    window_stride: int = 1
    # "every-step": a window ends at every window_stride-th control step; "cover": the fewest
    # windows that supervise every step (short demos: one whole-demo window per stride phase)
    windows: str = "every-step"
    num_workers: int = 0
    cache_dir: str | None = None      # feature-cache folder (default: beside the dataset)
    rebuild_cache: bool = False       # rebuild a stale feature cache instead of failing
    # demonstrations held out of training for a validation loss (evenly spaced through the file,
    # the same ones for every seed; see prism.training.validation). 0: train on every demo
    val_demos: int = 0
    # train on the first max_demos demonstrations of the file only (collection order; None: all), so that
    # one large collection serves a study of how success grows with the number of demonstrations.
    # data.val_demos are held out of these
    max_demos: int | None = None
    # give each window its episode's memory class (ReMemBench ep_meta['memory_class']) for the
    # privileged diagnostic loss model.memory_label_weight; off for every benchmark entry
    memory_labels: bool = False
    # give each window its episode's last proprio state for the hindsight loss model.final_state_weight
    # (read from the demonstration itself: any dataset with state keys has it)
    final_states: bool = False
    # with DAgger-style files (prism dagger): supervise only the steps from each episode's handover on, where
    # the expert acted (HG-DAgger); the policy's steps before it stay in memory as context. Expert demos
    # (no handover step) are supervised throughout
    supervise_from_handover: bool = False

    def __post_init__(self) -> None:
        _check(isinstance(self.path, str), f"data.path must be a string, got {self.path!r}")
        _check(not self.extra_paths or bool(self.path),
               f"data.extra_paths={list(self.extra_paths)} but data.path is empty: data.path is the first file")
        repeated = sorted({p for p in (self.path, *self.extra_paths) if (self.path, *self.extra_paths).count(p) > 1})
        _check(not repeated, f"data.extra_paths repeats {repeated}: give each demonstration file once")
        for name, modes in (("file_sampling", FILE_SAMPLING_MODES), ("instruction_std", INSTRUCTION_STD_MODES)):
            _check(getattr(self, name) in modes, f"data.{name} must be {' or '.join(map(repr, modes))}, "
                                                 f"got {getattr(self, name)!r}")
        _check(isinstance(self.dataset, str) and ":" in self.dataset,
               f"data.dataset must be 'module:callable' (e.g. {DEFAULT_DATASET!r}), got {self.dataset!r}")
        for name in ("memory_steps", "chunk_size", "text_dim"):
            _positive_int("data", name, getattr(self, name), allow_none=True)
        for name in ("memory_stride", "window_stride"):
            _positive_int("data", name, getattr(self, name))
        _positive_int("data", "max_demos", self.max_demos, allow_none=True)
        if self.encoder_id is not None:
            try:
                encoder_kind(self.encoder_id)
            except EncoderIdError as e:
                raise ConfigError(f"data.encoder_id: {e} (or null to train on images)") from None
        _check(self.windows in ("every-step", "cover"),
               f"data.windows must be 'every-step' or 'cover', got {self.windows!r}")
        if self.text_encoder is not None:
            from .encoders.text import TEXT_ENCODERS  # only when set: torch stays out of config parsing

            _check(self.text_encoder in TEXT_ENCODERS,
                   f"data.text_encoder must be one of {list(TEXT_ENCODERS)} or null, got {self.text_encoder!r}")
        _check(isinstance(self.num_workers, int) and self.num_workers >= 0,
               f"data.num_workers must be an integer >= 0, got {self.num_workers!r}")
        _check(isinstance(self.val_demos, int) and not isinstance(self.val_demos, bool) and self.val_demos >= 0,
               f"data.val_demos must be an integer >= 0 (demonstrations held out for validation), "
               f"got {self.val_demos!r}")
        _check(self.max_demos is None or self.val_demos < self.max_demos,
               f"data.val_demos={self.val_demos} holds out all of data.max_demos={self.max_demos}: at least one "
               "demonstration must stay for training (lower data.val_demos or raise data.max_demos)")

    def dataset_kwargs(self, memory_steps: int, chunk_size: int, text_dim: int) -> dict[str, Any]:
        return dict(encoder_id=self.encoder_id, memory_steps=memory_steps, memory_stride=self.memory_stride,
                    chunk_size=chunk_size, state_keys=None if self.state_keys is None else list(self.state_keys),
                    cameras=None if self.cameras is None else list(self.cameras), text_dim=text_dim,
                    in_memory=self.in_memory, window_stride=self.window_stride,
                    **({"windows": self.windows} if self.windows != "every-step" else {}),
                    # only when set, so a custom dataset needs just the interface's arguments
                    **({"text_encoder": self.text_encoder} if self.text_encoder is not None else {}),
                    **({"cache_dir": self.cache_dir} if self.cache_dir is not None else {}),
                    **({"rebuild_cache": True} if self.rebuild_cache else {}),
                    **({"memory_labels": True} if self.memory_labels else {}),
                    **({"final_states": True} if self.final_states else {}),
                    **({"supervise_from_handover": True} if self.supervise_from_handover else {}))


@dataclass
class AugmentConfig:
    """The paper's augmentations, and a random shift. Brightness/contrast apply to
    ``observation.images.*`` only (one draw per window and camera); the shift to images and to cached
    ``patch`` features; with a learned encoder's cached features only the proprio noise applies."""

    proprio_noise_std: float = 0.0
    brightness: tuple[float, float] | None = None   # additive, drawn from U(lo, hi), images in [0, 1]
    contrast: tuple[float, float] | None = None     # factor around the image mean, U(lo, hi)
    shift: float = 0.0   # random shift by up to this fraction of the image side (pixels, or patch features)

    def __post_init__(self) -> None:
        _check(self.proprio_noise_std >= 0, f"train.augment.proprio_noise_std must be >= 0, got {self.proprio_noise_std}")
        _check(0 <= self.shift < 0.5, f"train.augment.shift is a fraction of the image side in [0, 0.5), got {self.shift}")
        for name in ("brightness", "contrast"):
            rng = getattr(self, name)
            if rng is not None:
                _check(len(rng) == 2 and rng[0] <= rng[1],
                       f"train.augment.{name} must be [low, high] with low <= high, got {rng!r}")
        if self.contrast is not None:
            _check(self.contrast[0] >= 0, f"train.augment.contrast must be >= 0, got {self.contrast!r}")


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping. Length: ``max_steps`` if set, else ``epochs`` x steps per epoch
    (windows // batch_size). Warm-up: ``warmup_steps`` if set, else ``warmup_epochs`` epochs; then
    cosine decay to ``min_lr_ratio`` x lr. ``batch_size`` is the global batch (all ranks and
    accumulation steps together)."""

    epochs: int = 200
    max_steps: int | None = None
    batch_size: int = 256
    grad_accum: int = 1
    lr: float = 5e-4
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    warmup_epochs: float = 2.0
    warmup_steps: int | None = None
    min_lr_ratio: float = 0.0
    grad_clip: float | None = 1.0
    ema_decay: float | None = None
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    precision: str = "fp32"
    device: str = "auto"
    threads: int | None = None
    freeze: tuple[str, ...] = ()
    init_from: str | None = None
    log_every: int = 10
    checkpoint_every: int = 500
    val_every: int | None = None       # validation loss every N steps (with data.val_demos; None: checkpoint_every)
    keep_checkpoints: int = 3
    tensorboard: bool = True
    progress: bool = True
    ddp_find_unused_parameters: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.augment, Mapping):
            self.augment = _build(AugmentConfig, self.augment, "train.augment")
        _positive_int("train", "epochs", self.epochs)
        _positive_int("train", "max_steps", self.max_steps, allow_none=True)
        _positive_int("train", "batch_size", self.batch_size)
        _positive_int("train", "grad_accum", self.grad_accum)
        _positive_int("train", "log_every", self.log_every)
        _positive_int("train", "checkpoint_every", self.checkpoint_every)
        _positive_int("train", "val_every", self.val_every, allow_none=True)
        _positive_int("train", "keep_checkpoints", self.keep_checkpoints)
        _positive_int("train", "threads", self.threads, allow_none=True)
        _check(self.lr > 0, f"train.lr must be > 0, got {self.lr}")
        _check(self.weight_decay >= 0, f"train.weight_decay must be >= 0, got {self.weight_decay}")
        _check(len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),
               f"train.betas must be two numbers in [0, 1), got {self.betas!r}")
        _check(self.eps > 0, f"train.eps must be > 0, got {self.eps}")
        _check(self.warmup_epochs >= 0, f"train.warmup_epochs must be >= 0, got {self.warmup_epochs}")
        _check(self.warmup_steps is None or (isinstance(self.warmup_steps, int) and self.warmup_steps >= 0),
               f"train.warmup_steps must be an integer >= 0 or null, got {self.warmup_steps!r}")
        _check(0 <= self.min_lr_ratio <= 1, f"train.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")
        _check(self.grad_clip is None or self.grad_clip > 0,
               f"train.grad_clip must be > 0 or null (no clipping), got {self.grad_clip}")
        _check(self.ema_decay is None or 0 < self.ema_decay < 1,
               f"train.ema_decay must be in (0, 1) or null (no EMA), got {self.ema_decay}")
        _check(self.precision in PRECISIONS, f"train.precision must be one of {PRECISIONS}, got {self.precision!r}")
        _check(self.device in DEVICES or self.device.startswith("cuda:"),
               f"train.device must be one of {DEVICES} or 'cuda:<index>', got {self.device!r}")
        _check(all(isinstance(p, str) and p for p in self.freeze),
               f"train.freeze must be a list of parameter-name prefixes, got {self.freeze!r}")


@dataclass
class RunConfig:
    """One training run. ``name`` is the run folder under ``output_dir``."""

    name: str = "run"
    output_dir: str = "runs"
    seed: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        if isinstance(self.model, Mapping):
            self.model = ModelConfig.from_dict(self.model)
        if isinstance(self.data, Mapping):
            self.data = _build(DataConfig, self.data, "data")
        if isinstance(self.train, Mapping):
            self.train = _build(TrainConfig, self.train, "train")
        _check(isinstance(self.name, str) and self.name and "/" not in self.name and self.name not in (".", ".."),
               f"name must be a folder name without '/', got {self.name!r}")
        _check(isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0,
               f"seed must be an integer >= 0, got {self.seed!r}")
        encoder = self.data.encoder_id
        _check(not self.train.augment.shift or encoder is None or encoder_kind(encoder) == "patch",
               f"train.augment.shift={self.train.augment.shift} shifts pixels or the pooled image of "
               f"patch<K> features; data.encoder_id={encoder!r} features were encoded by a learned "
               f"network and cannot be shifted after the fact: use a patch encoder or images")
        # each auxiliary loss needs its per-episode target from the dataset
        for weight_field, data_flag, target, hint in (
                ("memory_label_weight", "memory_labels", "memory class", " (ReMemBench data records it)"),
                ("final_state_weight", "final_states", "last proprio state", "")):
            weight = self.model.overrides.get(weight_field, 0.0)
            _check(not weight or getattr(self.data, data_flag),
                   f"model.{weight_field}={weight} trains on each episode's {target}: set "
                   f"data.{data_flag}=true too{hint}")

    @property
    def run_dir(self) -> Path:
        return Path(self.output_dir) / self.name

    # ------------------------------------------------------------------ (de)serialisation --
    def to_dict(self) -> dict[str, Any]:
        out = {"name": self.name, "output_dir": self.output_dir, "seed": self.seed,
               "model": self.model.to_dict(), "data": _plain(dataclasses.asdict(self.data)),
               "train": _plain(dataclasses.asdict(self.train))}
        return out

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=False)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "config") -> "RunConfig":
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: a run config is a mapping with sections model/data/train, "
                              f"got {type(data).__name__}")
        return _build(cls, data, "", source)

    def with_overrides(self, overrides: list[str] | tuple[str, ...]) -> "RunConfig":
        """A validated copy with dotted ``key=value`` overrides applied (e.g. for a grid of runs)."""
        return type(self).from_dict(apply_overrides(self.to_dict(), overrides))

    @classmethod
    def load(cls, path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> "RunConfig":
        """Read a YAML file (and the ``base:`` files it builds on) and apply dotted ``key=value`` overrides.
        A value that only an override makes wrong is reported as that override's, not the file's."""
        data = read_recipe(path)
        merged = apply_overrides(data, overrides)
        try:
            return cls.from_dict(merged, source=str(path))
        except ConfigError as e:
            culprit = _breaking_override(cls, data, overrides)
            if culprit is None:
                raise
            raise ConfigError(f"{path} with the override {culprit!r}: "
                              f"{str(e).removeprefix(f'{path}: ')}") from None


def _breaking_override(cls, data: dict[str, Any], overrides) -> str | None:
    """The first override with which the config stops building (None: the file alone is wrong)."""
    for k in range(len(overrides) + 1):
        try:
            cls.from_dict(apply_overrides(data, overrides[:k]))
        except ConfigError:
            return overrides[k - 1] if k else None
    return None


# ---------------------------------------------------------------------- files -------------
def read_recipe(path: str | Path, _chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A config file as a plain mapping. ``base: other.yaml`` (relative to this file's folder) starts
    from that file and lays this one over it: sections are merged field by field, anything else is
    replaced, so a recipe states only how it differs (``configs/lite.yaml`` builds on the quickstart's)."""
    path = Path(path)
    if not path.is_file():
        via = f" (the base of {_chain[-1]})" if _chain else ""
        raise FileNotFoundError(f"config file {path}{via} not found (see configs/ for examples)")
    if path.resolve() in _chain:
        loop = " -> ".join(str(p) for p in (*_chain, path.resolve()))
        raise ConfigError(f"{path}: its base: files lead back to itself ({loop}); remove one base: line")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path} is not valid YAML: {e}") from e
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: a run config is a mapping with sections model/data/train, "
                          f"got {type(data).__name__}")
    data = dict(data)
    if "base" not in data:
        return data
    base = data.pop("base")
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: base must be the file name of another config (e.g. base: quickstart.yaml), "
                          f"got {base!r}")
    return _merged(read_recipe(path.parent / base, (*_chain, path.resolve())), data)


def _merged(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value
    return out


# ---------------------------------------------------------------------- overrides ---------
def apply_overrides(data: Mapping[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``["train.lr=1e-3", "model.memory_steps=32"]`` applied to a nested dict (a copy)."""
    import copy

    out = copy.deepcopy(dict(data))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.field=value (e.g. train.lr=1e-3)")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        if not all(parts):
            raise ConfigError(f"override {item!r}: {key!r} is not a dotted field name")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as e:
            raise ConfigError(f"override {item!r}: value {raw!r} is not valid YAML ({e})") from e
        node = out
        for p in parts[:-1]:
            nxt = node.get(p)
            if nxt is None:
                nxt = node[p] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(f"override {item!r}: {p!r} is a value, not a section")
            node = nxt
        node[parts[-1]] = value
    return out


# ---------------------------------------------------------------------- typed building ----
def _unknown_msg(dotted: str, key: str, known: set[str], what: str) -> str:
    close = difflib.get_close_matches(key, sorted(known), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown field {dotted!r}{hint}; {what} are: {', '.join(sorted(known))}"


def _build(cls: type, data: Mapping[str, Any], prefix: str, source: str = "config"):
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: section {prefix or cls.__name__!r} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    kwargs = {}
    for key, value in data.items():
        dotted = f"{prefix}.{key}" if prefix else str(key)
        if key not in known:
            raise ConfigError(f"{source}: " + _unknown_msg(dotted, str(key), known,
                                                          f"the fields of {prefix or 'the top level'}"))
        if key == "model" and cls is RunConfig:
            if not isinstance(value, Mapping):
                raise ConfigError(f"{source}: section 'model' must be a mapping (policy: <name>, fields...), got {value!r}")
            try:
                kwargs[key] = ModelConfig.from_dict(value)
            except ConfigError as e:
                raise ConfigError(f"{source}: {e}") from None
        elif dataclasses.is_dataclass(hints[key]):
            kwargs[key] = _build(hints[key], value if value is not None else {}, dotted, source)
        else:
            kwargs[key] = _coerce(value, hints[key], dotted)
    try:
        return cls(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None


def _coerce(value: Any, tp: Any, name: str) -> Any:
    """Convert a YAML value to the declared type, or raise naming the field."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, name)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{name}: {value!r} matches none of {tp}")
    if tp is Any:
        return value
    if origin is tuple:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{name}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{name} must be a list of {len(args)} values, got {value!r}")
        return tuple(_coerce(v, a, f"{name}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{name} must be a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{name} must be true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{name} must be a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        raise ConfigError(f"{name} must be a string, got {value!r}")
    return value


def _plain(value: Any) -> Any:
    """YAML-safe plain values (tuples -> lists)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


__all__ = ["RunConfig", "ModelConfig", "DataConfig", "TrainConfig", "AugmentConfig", "apply_overrides", "read_recipe",
           "LAYOUT_FIELDS", "PRECISIONS"]
