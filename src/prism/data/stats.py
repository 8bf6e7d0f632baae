"""Normalisation statistics (mean / std per dimension), computed once and saved with the model.

Format (what ``Policy.set_normalization`` takes): ``{"observation.state": {"mean", "std", "min",
"max", "count"}, "action": {...}, "task": {...}}`` with lists of floats ("task": the instruction
embeddings, one sample per demo, used by ``normalize_language``). Dimensions that never vary (std below
``MIN_STD``, e.g. the base/torso actions of a lite task) get std 1, so they normalise to 0
instead of blowing up tiny numerical noise.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

MIN_STD = 1e-6


class RunningStats:
    """Streaming per-dimension mean/std in float64 (feed arrays (n, D) chunk by chunk)."""

    def __init__(self, dim: int):
        self.dim = dim
        self.count = 0
        self.sum = np.zeros(dim)
        self.sumsq = np.zeros(dim)
        self.min = np.full(dim, np.inf)
        self.max = np.full(dim, -np.inf)

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.dim)
        if not np.isfinite(x).all():
            raise ValueError(f"normalization statistics: input contains {int((~np.isfinite(x)).sum())} NaN/inf values")
        self.count += len(x)
        self.sum += x.sum(0)
        self.sumsq += (x * x).sum(0)
        if len(x):
            self.min = np.minimum(self.min, x.min(0))
            self.max = np.maximum(self.max, x.max(0))

    def result(self) -> dict[str, list[float] | int]:
        if self.count == 0:
            raise ValueError("normalization statistics: no samples")
        mean = self.sum / self.count
        std = np.sqrt(np.maximum(self.sumsq / self.count - mean ** 2, 0.0))
        std = np.where(std < MIN_STD, 1.0, std)
        return {"mean": mean.tolist(), "std": std.tolist(), "min": self.min.tolist(), "max": self.max.tolist(),
                "count": int(self.count)}


def compute_stats(arrays: Mapping[str, np.ndarray | Iterable[np.ndarray]]) -> dict[str, dict]:
    """``{key: array (N, D) or iterable of chunks}`` -> ``{key: {"mean", "std", ...}}``."""
    out = {}
    for key, value in arrays.items():
        chunks = [value] if isinstance(value, np.ndarray) else list(value)
        if not chunks:
            raise ValueError(f"normalization statistics for {key!r}: no data")
        rs = RunningStats(int(np.asarray(chunks[0]).reshape(len(chunks[0]), -1).shape[1]))
        for c in chunks:
            rs.update(c)
        out[key] = rs.result()
    return out


def save_stats(stats: Mapping[str, Mapping], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(stats, indent=2, sort_keys=True))
    os.replace(tmp, path)
    return path


def load_stats(path: str | Path) -> dict[str, dict]:
    path = Path(path)
    try:
        stats = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read normalization statistics {path}: {e}") from e
    for key, entry in stats.items():
        if not isinstance(entry, dict) or "mean" not in entry or "std" not in entry:
            raise ValueError(f"{path}: entry {key!r} needs 'mean' and 'std' lists")
    return stats
