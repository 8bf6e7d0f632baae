"""Atomic writing of demonstrations in robomimic's HDF5 layout (RoboCasa key names).

Layout (docs/interfaces.md section 3)::

    data/                 attrs: env_args (JSON), total (int), remembench_collection (JSON
                                 settings a resume must match), writer (format version)
      demo_0/             attrs: num_samples, model_file (MJCF XML), ep_meta (JSON), content_sha256
        actions           (N, Da) float32
        states            (N, S) float64
        rewards, dones    (N,) (robomimic's optional keys; cheap, and robomimic tools expect them)
        executed_actions  (N, Da) float32, only in demos collected with execution perturbations: what
                          the env was stepped with (``actions`` holds the expert's labels)
        obs/<key>         (N, ...) one dataset per observation key (images uint8 (N, H, W, 3))

Every write goes to a temporary name in the destination folder and is moved into place with
``os.replace`` once the file is closed and flushed to disk, so a reader (or a resumed
collection) never sees a half-written file, even after ``kill -9``.

``content_sha256`` is a digest of the demo's datasets (see :func:`demo_digest`), so readers get
a cheap, complete content identity without hashing every image byte again. The algorithm is
documented here and re-implemented by ``prism.data.hdf5`` (remembench never imports prism):
sha256 over the demo's datasets in sorted order of their path relative to the demo group
(``actions``, ``dones``, ``obs/<key>``..., ``rewards``, ``states``), each contributing
``path``, ``dtype.str``, ``shape`` (as text) separated by NUL bytes, then its C-order bytes.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import h5py
import numpy as np

# Versioned so readers can tell which writer produced a file.
WRITER_VERSION = "remembench-hdf5-1"
COMPRESSIONS = (None, "lzf", "gzip")


class DemoWriteError(ValueError):
    """An episode that cannot be written as given; the message names the key and the shapes."""


def to_jsonable(value: Any) -> Any:
    """Turn numpy scalars/arrays (and tuples) inside ep_meta/env_args into plain JSON types."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def dumps_json(value: Any) -> str:
    try:
        return json.dumps(to_jsonable(value), sort_keys=True)
    except TypeError as e:
        raise DemoWriteError(f"metadata is not JSON-serialisable ({e}); convert it to plain "
                             f"str/int/float/list/dict before recording") from e


@dataclass
class EpisodeRecord:
    """One finished demonstration, held in memory until it is written.

    obs maps observation key -> (N, ...) array; images must be uint8 (N, H, W, 3).
    """

    actions: np.ndarray
    states: np.ndarray
    obs: dict[str, np.ndarray]
    model_file: str = ""
    ep_meta: dict[str, Any] = field(default_factory=dict)
    rewards: np.ndarray | None = None
    # the actions the env was stepped with, where they differ from the recorded expert labels
    # (collection with execution perturbations); replaying these from the reset reproduces ``states``
    executed_actions: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.actions = np.asarray(self.actions, dtype=np.float32)
        if self.actions.ndim != 2 or self.actions.shape[0] == 0:
            raise DemoWriteError(f"actions must have shape (N, Da) with N >= 1, got {self.actions.shape}")
        n = self.actions.shape[0]
        self.states = np.asarray(self.states, dtype=np.float64)
        if self.states.ndim != 2 or self.states.shape[0] != n:
            raise DemoWriteError(f"states must have shape (N={n}, S), got {self.states.shape}")
        if not self.obs:
            raise DemoWriteError("obs is empty: an episode needs at least one observation key")
        for key, value in list(self.obs.items()):
            arr = np.asarray(value)
            if arr.dtype.kind not in "biuf":
                raise DemoWriteError(f"obs key {key!r} has dtype {arr.dtype}; only numeric arrays are "
                                     f"stored (put strings such as the instruction in ep_meta)")
            if arr.ndim == 0 or arr.shape[0] != n:
                raise DemoWriteError(f"obs key {key!r} has shape {arr.shape}, expected ({n}, ...) to "
                                     f"match the {n} actions")
            self.obs[key] = arr
        if self.rewards is None:
            self.rewards = np.zeros(n, dtype=np.float32)
        self.rewards = np.asarray(self.rewards, dtype=np.float32).reshape(-1)
        if self.rewards.shape[0] != n:
            raise DemoWriteError(f"rewards must have shape ({n},), got {self.rewards.shape}")
        if self.executed_actions is not None:
            self.executed_actions = np.asarray(self.executed_actions, dtype=np.float32)
            if self.executed_actions.shape != self.actions.shape:
                raise DemoWriteError(f"executed_actions must have the actions' shape {self.actions.shape}, "
                                     f"got {self.executed_actions.shape}")

    @property
    def num_samples(self) -> int:
        return int(self.actions.shape[0])

    def datasets(self) -> dict[str, np.ndarray]:
        """Every dataset of the demo group by relative path (what the digest covers)."""
        dones = np.zeros(self.num_samples, dtype=np.uint8)
        dones[-1] = 1
        out = {"actions": self.actions, "states": self.states, "rewards": self.rewards, "dones": dones}
        if self.executed_actions is not None:
            out["executed_actions"] = self.executed_actions
        out.update({f"obs/{k}": v for k, v in self.obs.items()})
        return out


def demo_digest(datasets: Iterable[tuple[str, np.ndarray]]) -> str:
    """sha256 of a demo's datasets; see the module docstring for the exact recipe."""
    h = hashlib.sha256()
    for path, arr in sorted(datasets, key=lambda item: item[0]):
        arr = np.ascontiguousarray(arr)
        h.update(f"{path}\0{arr.dtype.str}\0{tuple(arr.shape)}\0".encode())
        h.update(memoryview(arr).cast("B"))
    return h.hexdigest()


def _is_image(arr: np.ndarray) -> bool:
    return arr.dtype == np.uint8 and arr.ndim == 4 and arr.shape[-1] in (1, 3, 4)


def write_demo_group(group: h5py.Group, episode: EpisodeRecord, compression: str | None = "lzf") -> None:
    """Write one episode's datasets and attrs into an (empty) demo group."""
    if compression not in COMPRESSIONS:
        raise DemoWriteError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
    datasets = episode.datasets()
    for path, arr in datasets.items():
        if _is_image(arr):
            # One chunk per frame: samplers read a few frames of long episodes at a time.
            group.create_dataset(path, data=arr, chunks=(1,) + arr.shape[1:], compression=compression)
        else:
            group.create_dataset(path, data=arr)
    group.attrs["num_samples"] = episode.num_samples
    group.attrs["model_file"] = episode.model_file
    group.attrs["ep_meta"] = dumps_json(episode.ep_meta)
    group.attrs["content_sha256"] = demo_digest(datasets.items())


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a directory be opened
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def temp_path_for(path: Path) -> Path:
    """A temporary name beside ``path`` (same file system, so os.replace is atomic)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


@contextlib.contextmanager
def atomic_h5(path: str | Path):
    """Open a new HDF5 file that appears at ``path`` only once it is complete.

    On any error the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    tmp = temp_path_for(path)
    tmp.unlink(missing_ok=True)
    try:
        with h5py.File(tmp, "w") as f:  # default libver: readable by older HDF5 builds
            yield f
            f.flush()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_data_attrs(data: h5py.Group, env_args: Mapping[str, Any], collection: Mapping[str, Any],
                     total: int) -> None:
    data.attrs["env_args"] = dumps_json(env_args)
    data.attrs["total"] = int(total)
    data.attrs["remembench_collection"] = dumps_json(collection)
    data.attrs["writer"] = WRITER_VERSION


def write_episode_file(path: str | Path, episode: EpisodeRecord, env_args: Mapping[str, Any],
                       collection: Mapping[str, Any], compression: str | None = "lzf") -> Path:
    """Write one episode as a complete one-demo file (``data/demo_0``), atomically.

    These part files are themselves valid robomimic files, so a killed collection's finished
    episodes stay readable by any robomimic-layout reader.
    """
    path = Path(path)
    with atomic_h5(path) as f:
        data = f.create_group("data")
        write_demo_group(data.create_group("demo_0"), episode, compression)
        write_data_attrs(data, env_args, collection, episode.num_samples)
    return path


def merge_demo_sources(out: str | Path, sources: list[tuple[Path, str]], env_args: Mapping[str, Any],
                       collection: Mapping[str, Any]) -> Path:
    """Write ``out`` atomically with ``data/demo_i`` copied from ``sources[i] = (file, demo name)``
    (the demo group ``data/<demo name>`` of that file).

    Chunks are copied as stored (no re-compression), so the merge is I/O bound.
    """
    out = Path(out)
    total = 0
    with atomic_h5(out) as f:
        data = f.create_group("data")
        for i, (src_path, src_demo) in enumerate(sources):
            with h5py.File(src_path, "r") as src:
                demo = src["data"][src_demo]
                src.copy(demo, data, name=f"demo_{i}")
                total += int(demo.attrs["num_samples"])
        write_data_attrs(data, env_args, collection, total)
    return out
