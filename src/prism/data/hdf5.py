"""Read demonstration HDF5 files: robomimic, RoboCasa (v0.2), LIBERO and ReMemBench layouts.

All four share robomimic's skeleton ``data/demo_i/{actions, obs/<key>, states}``; they differ in
where the language and the metadata live:

============  =====================================================  ===============================
format        instruction                                            typical obs keys
============  =====================================================  ===============================
robomimic     none                                                   agentview_image, robot0_eef_pos
robocasa      ``demo.attrs['ep_meta']`` JSON, key ``'lang'``          robot0_agentview_left_image, ...
libero        ``data.attrs['problem_info']`` JSON,                    agentview_rgb, eye_in_hand_rgb,
              key ``'language_instruction'``                         joint_states, gripper_states
remembench    ``demo.attrs['ep_meta']`` JSON, ``'lang'``/``'instruction'``  robot0_agentview_center_image
============  =====================================================  ===============================

Rows are read lazily (``obs(demo, key, index)`` reads only the requested rows), so long-history
samplers never load whole episodes. LIBERO stores images in its ``macros_image_convention``
(``"opengl"``: upside down); :attr:`DemoFile.image_convention` reports it and images are
returned as stored.

``DemoFile`` pickles by path (it reopens the file on unpickling), so it can be handed to
DataLoader worker processes.
"""

from __future__ import annotations

import hashlib
import json
import re
from functools import cached_property
from pathlib import Path
from typing import Any

import h5py
import numpy as np

FORMATS = ("robomimic", "robocasa", "libero", "remembench")
_DEMO_NAME = re.compile(r"^demo_?(\d+)$")
# Datasets up to this size are hashed in full; bigger ones (images) by a sample of rows.
_FULL_HASH_BYTES = 4 << 20
_SAMPLED_ROWS = 8
_VALIDATE_BLOCK_ROWS = 256


class DatasetError(ValueError):
    """A demonstration file that cannot be used as asked: the message names the file, the demo
    and the key, and says what to do."""


def _natural_key(name: str) -> tuple[int, str]:
    m = _DEMO_NAME.match(name)
    return (int(m.group(1)), name) if m else (1 << 62, name)


def _text(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _text(value.item())
    return str(value)


def _demo_digest(group: h5py.Group) -> str:
    """Recompute ``content_sha256`` as written by ``remembench.hdf5_writer.demo_digest``:
    sha256 over the demo's datasets sorted by relative path, each as
    ``path NUL dtype.str NUL shape NUL`` followed by its C-order bytes."""
    h = hashlib.sha256()
    for path, ds in sorted(_datasets(group), key=lambda item: item[0]):
        arr = np.ascontiguousarray(ds[()])
        h.update(f"{path}\0{arr.dtype.str}\0{tuple(arr.shape)}\0".encode())
        h.update(memoryview(arr).cast("B"))
    return h.hexdigest()


def _datasets(group: h5py.Group, prefix: str = "") -> list[tuple[str, h5py.Dataset]]:
    out = []
    for name, item in group.items():
        path = f"{prefix}{name}"
        if isinstance(item, h5py.Dataset):
            out.append((path, item))
        elif isinstance(item, h5py.Group):
            out.extend(_datasets(item, path + "/"))
    return out


class DemoFile:
    """One demonstration file, opened read-only. See the module docstring for the formats.

    Attributes: ``path``, ``format``, ``demo_keys`` (natural order: demo_0, demo_1, ..., demo_10),
    ``obs_keys`` (keys under obs/ present in every demo), ``env_args`` (dict).
    """

    def __init__(self, path: str | Path, format: str = "auto"):
        self.path = Path(path)
        if format != "auto" and format not in FORMATS:
            raise DatasetError(f"{self.path}: unknown format {format!r}; use one of "
                               f"{', '.join(FORMATS)} or 'auto'")
        if self.path.is_dir():
            raise DatasetError(f"{self.path} is a folder, not an HDF5 file; pass the .hdf5 file itself")
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: no such file; check the path (collect one with "
                               f"`remembench collect TASK --episodes N --out {self.path}`)")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as e:
            raise DatasetError(
                f"{self.path}: cannot be opened as HDF5 ({e}). The file is corrupt or truncated (an "
                f"interrupted download, copy or write?): fetch or copy it again; a ReMemBench file "
                f"can be re-collected with `remembench collect`, which resumes from finished "
                f"episodes") from None
        try:
            self._open(format)
        except BaseException:
            self._f.close()
            raise

    def _open(self, format: str) -> None:
        data = self._f.get("data")
        if not isinstance(data, h5py.Group):
            raise DatasetError(f"{self.path}: no 'data' group at the root (found {sorted(self._f)}); "
                               f"expected robomimic's layout data/demo_0/actions, data/demo_0/obs/<key>")
        self._data = data
        self.demo_keys: list[str] = sorted(
            (k for k, v in data.items() if isinstance(v, h5py.Group) and _DEMO_NAME.match(k)),
            key=_natural_key)
        if not self.demo_keys:
            raise DatasetError(f"{self.path}: 'data' holds no demo groups (found {sorted(data)[:10]}); "
                               f"expected data/demo_0, data/demo_1, ...")
        self.env_args: dict = self._json_attr(data.attrs, "env_args", "data")
        self._problem_info: dict = self._json_attr(data.attrs, "problem_info", "data")
        self.format: str = self._detect_format() if format == "auto" else format
        self.image_convention: str | None = (_text(data.attrs["macros_image_convention"])
                                             if "macros_image_convention" in data.attrs else None)
        common: set[str] | None = None
        for demo in self.demo_keys:
            obs = self._data[demo].get("obs")
            keys = set(obs) if isinstance(obs, h5py.Group) else set()
            common = keys if common is None else common & keys
        self.obs_keys: list[str] = sorted(common or ())

    def _detect_format(self) -> str:
        attrs = self._data.attrs
        if "problem_info" in attrs or "bddl_file_name" in attrs:
            return "libero"
        if "remembench_collection" in attrs or _text(attrs.get("writer", "")).startswith("remembench"):
            return "remembench"
        first = self._data[self.demo_keys[0]]
        kwargs = self.env_args.get("env_kwargs", {}) if isinstance(self.env_args, dict) else {}
        if "ep_meta" in first.attrs or (isinstance(kwargs, dict) and "layout_ids" in kwargs):
            return "robocasa"
        return "robomimic"

    def _json_attr(self, attrs, key: str, where: str) -> dict:
        if key not in attrs:
            return {}
        raw = _text(attrs[key])
        try:
            value = json.loads(raw) if raw.strip() else {}
        except json.JSONDecodeError as e:
            raise DatasetError(f"{self.path}: {where}.attrs[{key!r}] is not valid JSON ({e}); the file "
                               f"was written incorrectly: rewrite that attribute or re-export the file") from None
        if not isinstance(value, dict):
            raise DatasetError(f"{self.path}: {where}.attrs[{key!r}] should be a JSON object, got "
                               f"{type(value).__name__}")
        return value

    # ------------------------------------------------------------------ access
    def _demo(self, demo: str) -> h5py.Group:
        if demo not in self.demo_keys:
            shown = ", ".join(self.demo_keys[:5]) + (", ..." if len(self.demo_keys) > 5 else "")
            raise DatasetError(f"{self.path}: no demo {demo!r}; the file has {len(self.demo_keys)} "
                               f"demos ({shown})")
        return self._data[demo]

    def _dataset(self, demo: str, key: str) -> h5py.Dataset:
        group = self._demo(demo)
        ds = group.get(key)
        if not isinstance(ds, h5py.Dataset):
            if key.startswith("obs/"):
                obs = group.get("obs")
                have = sorted(obs) if isinstance(obs, h5py.Group) else []
                raise DatasetError(f"{self.path}: demo {demo!r} has no obs key {key[4:]!r} (it has: "
                                   f"{', '.join(have) or 'no obs group'}); use one of the file's "
                                   f"obs_keys {self.obs_keys} or re-export the file with that key")
            raise DatasetError(f"{self.path}: demo {demo!r} has no dataset {key!r} (it has: "
                               f"{', '.join(sorted(group))}); the file does not follow robomimic's layout")
        return ds

    def _read(self, demo: str, key: str, index: Any = ()) -> np.ndarray:
        ds = self._dataset(demo, key)
        try:
            return ds[index]
        except (OSError, RuntimeError) as e:
            raise DatasetError(f"{self.path}: demo {demo!r}, key {key!r}: cannot read the stored data "
                               f"({e}); the file is corrupt or truncated: fetch, copy or collect it "
                               f"again") from None

    def num_samples(self, demo: str) -> int:
        group = self._demo(demo)
        if "num_samples" in group.attrs:
            return int(group.attrs["num_samples"])
        return int(self._dataset(demo, "actions").shape[0])

    def actions(self, demo: str) -> np.ndarray:
        """(N, Da) float32."""
        actions = np.asarray(self._read(demo, "actions"), dtype=np.float32)
        if actions.ndim == 1:
            actions = actions[:, None]
        return actions

    def executed_actions(self, demo: str) -> np.ndarray | None:
        """(N, Da) float32: what was executed where it differs from the label (perturbed or driven
        steps, ``remembench collect``); None for a demo that records only its labels."""
        if not isinstance(self._demo(demo).get("executed_actions"), h5py.Dataset):
            return None
        executed = np.asarray(self._read(demo, "executed_actions"), dtype=np.float32)
        return executed[:, None] if executed.ndim == 1 else executed

    def obs(self, demo: str, key: str, index: Any = slice(None)) -> np.ndarray:
        """Rows ``index`` (int, slice, or sequence of ints in any order) of ``obs/<key>``; only
        those rows are read from disk."""
        ds = self._dataset(demo, f"obs/{key}")
        if isinstance(index, (int, np.integer, slice)):
            return self._read(demo, f"obs/{key}", index)
        idx = np.asarray(index)
        if idx.size == 0:
            idx = idx.astype(np.int64)
        if idx.dtype.kind not in "iu":
            raise TypeError(f"obs index must be an int, a slice or integer indices, got {idx.dtype}")
        n = ds.shape[0]
        flat = np.where(idx < 0, idx + n, idx).ravel()
        if flat.size and (flat.min() < 0 or flat.max() >= n):
            raise IndexError(f"{self.path}: demo {demo!r}, key {key!r}: index out of range for "
                             f"{n} rows (got {int(idx.min())}..{int(idx.max())})")
        # h5py wants increasing, unique indices: read those, then restore the order asked for.
        uniq, inverse = np.unique(flat, return_inverse=True)
        rows = self._read(demo, f"obs/{key}", uniq) if uniq.size else ds[0:0]
        return rows[inverse].reshape(idx.shape + ds.shape[1:])

    def ep_meta(self, demo: str) -> dict:
        group = self._demo(demo)
        meta = self._json_attr(group.attrs, "ep_meta", demo)
        if self.format == "libero" and self._problem_info:
            lang = self._problem_info.get("language_instruction", "")
            meta = {"lang": lang, "problem_info": self._problem_info, **meta}
        return meta

    def instruction(self, demo: str) -> str:
        """The demo's language instruction; "" if the file has none (robomimic)."""
        meta = self.ep_meta(demo)
        text = meta.get("lang") or meta.get("instruction") or meta.get("language_instruction") or ""
        if isinstance(text, list):  # some converters store one instruction per demo as a list
            text = text[0] if text else ""
        return str(text)

    # ------------------------------------------------------------------ identity and checks
    def content_hash(self) -> str:
        """Stable sha256 of the file's content, independent of its path and timestamps.

        Covers the metadata, every dataset's name/dtype/shape, all low-dim data in full and, for
        datasets over 4 MiB (images), a sample of rows plus the stored size, so it costs a few
        frame reads per demo instead of a pass over every pixel. Demos written by ReMemBench
        also carry a digest of all their bytes (``content_sha256``, part of the hashed
        metadata), so two ReMemBench files with equal hashes hold equal data;
        :meth:`validate` checks that digest against the stored bytes.
        """
        return self._content_hash

    @cached_property
    def _content_hash(self) -> str:
        h = hashlib.sha256()
        attrs = self._data.attrs
        for key in sorted(attrs):
            h.update(f"data.{key}={_text(attrs[key])}\0".encode())
        for demo in self.demo_keys:
            group = self._data[demo]
            h.update(f"{demo}\0".encode())
            for key in sorted(group.attrs):
                value = group.attrs[key]
                raw = value.tobytes() if isinstance(value, np.ndarray) else _text(value).encode()
                h.update(key.encode() + b"=" + hashlib.sha256(raw).digest())
            for path, ds in sorted(_datasets(group), key=lambda item: item[0]):
                h.update(f"{path}\0{ds.dtype.str}\0{ds.shape}\0".encode())
                if ds.shape == () or ds.nbytes <= _FULL_HASH_BYTES:
                    arr = np.ascontiguousarray(self._read(demo, path))
                else:
                    rows = np.unique(np.linspace(0, ds.shape[0] - 1, _SAMPLED_ROWS).astype(np.int64))
                    arr = np.ascontiguousarray(self._read(demo, path, rows))
                    h.update(str(ds.id.get_storage_size()).encode())
                h.update(memoryview(arr).cast("B"))
        return h.hexdigest()

    def validate(self) -> None:
        """Check every demo against the layout; raise DatasetError naming file, demo and key.

        Reads all stored data once (to find truncated or corrupt chunks), so it costs about one
        pass over the file.
        """
        reference: dict[str, tuple[tuple, np.dtype]] = {}
        ref_demo = self.demo_keys[0]
        ref_obs = self._obs_names(ref_demo)
        for demo in self.demo_keys:
            group = self._demo(demo)
            actions = self._dataset(demo, "actions")
            if actions.ndim not in (1, 2):
                raise DatasetError(f"{self.path}: demo {demo!r}, key 'actions': expected shape (N, Da), "
                                   f"got {actions.shape}")
            n = actions.shape[0]
            if "num_samples" in group.attrs and int(group.attrs["num_samples"]) != n:
                raise DatasetError(f"{self.path}: demo {demo!r}: attrs['num_samples'] = "
                                   f"{int(group.attrs['num_samples'])} but 'actions' has {n} rows; fix "
                                   f"the attribute or re-export the demo")
            obs_names = self._obs_names(demo)
            for missing in sorted(ref_obs - obs_names):
                raise DatasetError(f"{self.path}: demo {demo!r} has no obs key {missing!r}, which "
                                   f"{ref_demo!r} has; re-export the demo with that key or drop the "
                                   f"demo (readers use only keys every demo has)")
            for extra in sorted(obs_names - ref_obs):
                raise DatasetError(f"{self.path}: demo {demo!r} has obs key {extra!r}, which "
                                   f"{ref_demo!r} lacks; every demo must have the same obs keys")
            checks = [("actions", actions)] + [(f"obs/{k}", group["obs"][k]) for k in sorted(obs_names)]
            if isinstance(group.get("states"), h5py.Dataset):
                checks.append(("states", group["states"]))
            for key, ds in checks:
                if ds.ndim == 0 or ds.shape[0] != n:
                    raise DatasetError(f"{self.path}: demo {demo!r}, key {key!r}: {ds.shape[0] if ds.ndim else 0} "
                                       f"rows (shape {ds.shape}) but the demo has {n} actions; every "
                                       f"per-step dataset needs one row per action")
                if key != "states":
                    got = (ds.shape[1:], ds.dtype)
                    want = reference.setdefault(key, got)
                    if got[0] != want[0]:
                        raise DatasetError(f"{self.path}: demo {demo!r}, key {key!r}: per-step shape "
                                           f"{got[0]} differs from {want[0]} in {ref_demo!r}; all demos "
                                           f"must share shapes (resize/re-export the odd demo)")
            self.ep_meta(demo)  # raises on malformed JSON
            for key, ds in checks:
                for start in range(0, max(n, 1), _VALIDATE_BLOCK_ROWS):
                    self._read(demo, key, slice(start, start + _VALIDATE_BLOCK_ROWS))
            if "content_sha256" in group.attrs:
                stored = _text(group.attrs["content_sha256"])
                if _demo_digest(group) != stored:
                    raise DatasetError(f"{self.path}: demo {demo!r}: its data does not match the digest "
                                       f"recorded when it was written (content_sha256); the file was "
                                       f"modified or damaged: collect or copy it again")

    def _obs_names(self, demo: str) -> set[str]:
        obs = self._data[demo].get("obs")
        return set(obs) if isinstance(obs, h5py.Group) else set()

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        f = getattr(self, "_f", None)
        if f is not None and f.id.valid:
            f.close()

    def __enter__(self) -> "DemoFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        return {"path": str(self.path), "format": self.format}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], state["format"])

    def __len__(self) -> int:
        return len(self.demo_keys)

    def __repr__(self) -> str:
        return f"DemoFile({str(self.path)!r}, format={self.format!r}, demos={len(self.demo_keys)})"
