"""Frozen-feature cache: every camera frame of a dataset encoded once, stored as float16 tokens.

    prism cache-features --dataset demos.hdf5 --encoder patch16

writes ``demos.hdf5.features/<encoder id, sanitised>.h5`` (or under ``--cache-dir``):

```
/<demo>/<camera>      (N, K, D) float16      camera = obs key without "_image"
attrs: version, encoder_id, encoder_fingerprint, dataset_hash, dataset_path, num_tokens,
       feature_dim, cameras (JSON list)
```

The file is written to a temporary name and renamed when complete, so a cache that exists is
whole. A cache is *stale* when its encoder id, encoder fingerprint (weights hash), dataset
content hash, version or cameras do not match what is asked for. The library never uses a
stale cache silently: :func:`open_feature_cache` raises :class:`StaleCacheError` (naming the
file and the command that rebuilds it) unless ``rebuild=True``; the CLI rebuilds with a message.
A missing cache is built (the same code path as the CLI).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable, Iterable

import h5py
import numpy as np

from ..encoders.frozen import FrozenEncoder, encoder_fingerprint, load_frozen_encoder, sanitize_encoder_id

CACHE_VERSION = 1
IMAGE_SUFFIX = "_image"


class StaleCacheError(RuntimeError):
    """A feature cache that was built for another encoder, dataset content, or camera set."""


def open_demo_file(path: str | Path):
    """The dataset reader (``prism.data.hdf5.DemoFile``), imported lazily."""
    from .hdf5 import DemoFile

    return DemoFile(str(path))


def dataset_cameras(obs_keys: Iterable[str]) -> list[str]:
    """Camera names (obs keys ``<camera>_image``, suffix dropped), sorted."""
    return sorted(k[: -len(IMAGE_SUFFIX)] for k in obs_keys if k.endswith(IMAGE_SUFFIX))


def cache_dir_for(dataset: str | Path, cache_dir: str | Path | None = None) -> Path:
    return Path(cache_dir) if cache_dir is not None else Path(str(dataset) + ".features")


def cache_path(dataset: str | Path, encoder_id: str, cache_dir: str | Path | None = None) -> Path:
    """Where the cache of ``dataset`` for ``encoder_id`` lives."""
    return cache_dir_for(dataset, cache_dir) / f"{sanitize_encoder_id(encoder_id)}.h5"


def _rebuild_hint(dataset: str | Path, encoder_id: str) -> str:
    return (f"rebuild it with `prism cache-features --dataset {dataset} --encoder {encoder_id}` "
            "(or pass rebuild=True / rebuild_cache=True)")


def cache_problem(path: Path, encoder_id: str, fingerprint: str, dataset_hash: str,
                  cameras: Iterable[str] | None = None) -> str | None:
    """Why the cache at ``path`` cannot be used (None when it is up to date)."""
    if not path.is_file():
        return "it does not exist"
    try:
        with h5py.File(path, "r") as f:
            a = dict(f.attrs)
            have = json.loads(a.get("cameras", "[]"))
    except (OSError, ValueError) as e:
        return f"it cannot be read ({e})"
    if int(a.get("version", -1)) != CACHE_VERSION:
        return f"it has cache format version {a.get('version')}, this code writes {CACHE_VERSION}"
    if a.get("encoder_id") != encoder_id:
        return f"it was built for encoder {a.get('encoder_id')!r}, not {encoder_id!r}"
    if a.get("encoder_fingerprint") != fingerprint:
        return (f"the encoder (its weights or code) changed since it was built "
                f"(fingerprint {a.get('encoder_fingerprint')!r}, now {fingerprint!r})")
    if a.get("dataset_hash") != dataset_hash:
        return (f"the dataset content changed since it was built (hash {str(a.get('dataset_hash'))[:12]}..., "
                f"now {dataset_hash[:12]}...)")
    missing = sorted(set(cameras or ()) - set(have))
    if missing:
        return f"it has cameras {have}, not {missing}"
    return None


class FeatureCache:
    """Read access to a feature cache file (lazy h5py handle, re-opened after fork/pickling)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        with h5py.File(self.path, "r") as f:
            a = f.attrs
            self.encoder_id = str(a["encoder_id"])
            self.encoder_fingerprint = str(a["encoder_fingerprint"])
            self.dataset_hash = str(a["dataset_hash"])
            self.num_tokens = int(a["num_tokens"])
            self.feature_dim = int(a["feature_dim"])
            self.cameras = json.loads(a["cameras"])
            self.demo_keys = list(f.keys())
        self._file: h5py.File | None = None
        self._pid = -1
        self._dsets: dict[tuple[str, str], h5py.Dataset] = {}

    def _handle(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            self._file = h5py.File(self.path, "r")  # one handle per process: h5py handles do not survive fork
            self._pid = os.getpid()
            self._dsets = {}
        return self._file

    def dataset(self, demo: str, camera: str) -> h5py.Dataset:
        key = (demo, camera)
        f = self._handle()
        if key not in self._dsets:
            if demo not in f or camera not in f[demo]:
                raise KeyError(f"feature cache {self.path} has no features for demo {demo!r} camera {camera!r}; "
                               f"it has cameras {self.cameras}")
            self._dsets[key] = f[demo][camera]
        return self._dsets[key]

    def features(self, demo: str, camera: str, index=slice(None)) -> np.ndarray:
        """float16 tokens (n, K, D) of ``demo``'s frames ``index`` (slices with a step read one hyperslab)."""
        return self.dataset(demo, camera)[index]

    def num_samples(self, demo: str) -> int:
        return int(self.dataset(demo, self.cameras[0]).shape[0]) if self.cameras else 0

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file, self._dsets = None, {}

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.update(_file=None, _pid=-1, _dsets={})
        return state

    def __enter__(self) -> "FeatureCache":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def build_feature_cache(dataset: str | Path, encoder: str | FrozenEncoder, cameras: list[str] | None = None,
                        cache_dir: str | Path | None = None, chunk: int = 256,
                        log: Callable[[str], None] | None = print) -> Path:
    """Encode every frame of ``dataset`` with ``encoder`` and write the cache atomically. Returns its path."""
    enc = load_frozen_encoder(encoder) if isinstance(encoder, str) else encoder
    out = cache_path(dataset, enc.id, cache_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    t0 = time.time()
    frames = 0
    try:
        with open_demo_file(dataset) as src, h5py.File(tmp, "w") as dst:
            present = dataset_cameras(src.obs_keys)
            cams = list(cameras) if cameras else present
            missing = [c for c in cams if c not in present]
            if missing:
                raise ValueError(f"{dataset}: cameras {missing} not found (no obs key "
                                 f"{[c + IMAGE_SUFFIX for c in missing]}); cameras present: {present}")
            if not cams:
                raise ValueError(f"{dataset} has no camera observations (<camera>_image keys); "
                                 f"obs keys: {src.obs_keys}. Train without an encoder (state only) instead")
            dst.attrs.update(version=CACHE_VERSION, encoder_id=enc.id, encoder_fingerprint=enc.fingerprint,
                             dataset_hash=src.content_hash(), dataset_path=str(Path(dataset).resolve()),
                             num_tokens=enc.num_tokens, feature_dim=enc.feature_dim, cameras=json.dumps(cams))
            for i, demo in enumerate(src.demo_keys):
                n = src.num_samples(demo)
                group = dst.create_group(demo)
                for cam in cams:
                    ds = group.create_dataset(cam, shape=(n, enc.num_tokens, enc.feature_dim), dtype=np.float16)
                    for start in range(0, n, chunk):
                        imgs = np.asarray(src.obs(demo, cam + IMAGE_SUFFIX, slice(start, min(n, start + chunk))))
                        tokens = enc.encode(imgs).numpy()
                        half = tokens.astype(np.float16)
                        if not np.isfinite(half).all():
                            raise ValueError(f"encoder {enc.id!r} produced values beyond float16 range "
                                             f"(max |x| = {np.abs(tokens).max():.3g}) on {demo}/{cam}")
                        ds[start:start + len(half)] = half
                    frames += n
                if log and (i + 1) % max(1, len(src.demo_keys) // 10) == 0:
                    log(f"[cache-features] {i + 1}/{len(src.demo_keys)} demos, {frames} frames, "
                        f"{frames / max(time.time() - t0, 1e-9):.0f} frames/s")
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    if log:
        log(f"[cache-features] wrote {out} ({frames} frames, K={enc.num_tokens}, D={enc.feature_dim}, "
            f"{time.time() - t0:.1f} s)")
    return out


def open_feature_cache(dataset: str | Path, encoder_id: str, cameras: list[str] | None = None,
                       cache_dir: str | Path | None = None, rebuild: bool = False,
                       dataset_hash: str | None = None, log: Callable[[str], None] | None = print) -> FeatureCache:
    """The up-to-date cache of ``dataset`` for ``encoder_id``: built when missing, rebuilt when stale
    only if ``rebuild``; otherwise a stale cache raises :class:`StaleCacheError`."""
    path = cache_path(dataset, encoder_id, cache_dir)
    if dataset_hash is None:
        with open_demo_file(dataset) as src:
            dataset_hash = src.content_hash()
    problem = cache_problem(path, encoder_id, encoder_fingerprint(encoder_id), dataset_hash, cameras)
    if problem == "it does not exist":
        build_feature_cache(dataset, encoder_id, cameras, cache_dir, log=log)
    elif problem is not None:
        if not rebuild:
            raise StaleCacheError(f"feature cache {path} is stale: {problem}; {_rebuild_hint(dataset, encoder_id)}")
        if log:
            log(f"[cache-features] {path} is stale ({problem}); rebuilding")
        build_feature_cache(dataset, encoder_id, cameras, cache_dir, log=log)
    return FeatureCache(path)


# --------------------------------------------------------------------------- CLI -----------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", nargs="+", required=True, help="HDF5 demonstration file(s)")
    p.add_argument("--encoder", required=True,
                   help="frozen encoder id: patch<K> (e.g. patch16), cnn-random, vit-mae:<folder>, resnet18:<file>")
    p.add_argument("--cameras", nargs="*", default=None, help="camera names (default: every <camera>_image key)")
    p.add_argument("--cache-dir", default=None, help="where to write (default: <dataset>.features/)")
    p.add_argument("--force", action="store_true", help="rebuild even when the cache is up to date")
    p.add_argument("--batch-size", type=int, default=256, help="frames encoded per batch")
    p.add_argument("--device", default="cpu", help="torch device for the encoder")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def run(args: argparse.Namespace) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    if len(args.dataset) > 1 and args.cache_dir:
        print("prism cache-features: --cache-dir needs a single --dataset (caches are named by encoder id only)",
              file=sys.stderr)
        return 2
    try:
        _cache_all(args)
    except (ValueError, FileNotFoundError, StaleCacheError) as e:  # EncoderIdError, DatasetError are ValueErrors
        print(f"prism cache-features: {e}", file=sys.stderr)
        return 2
    return 0


def _cache_all(args: argparse.Namespace) -> None:
    encoder = load_frozen_encoder(args.encoder, device=args.device, batch_size=args.batch_size)
    for dataset in args.dataset:
        path = cache_path(dataset, encoder.id, args.cache_dir)
        with open_demo_file(dataset) as src:
            dhash = src.content_hash()
        problem = cache_problem(path, encoder.id, encoder.fingerprint, dhash, args.cameras)
        if problem is None and not args.force:
            print(f"[cache-features] {path} is up to date (encoder {encoder.id}, dataset {dhash[:12]}...)")
            continue
        if problem not in (None, "it does not exist"):
            print(f"[cache-features] {path} is stale: {problem}; rebuilding")
        build_feature_cache(dataset, encoder, args.cameras, args.cache_dir, chunk=args.batch_size)
