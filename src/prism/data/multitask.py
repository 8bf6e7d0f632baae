"""Several demonstration files read as one training set: one policy for several tasks.

``MultiFileDataset`` concatenates datasets built with the same arguments (``data.path`` plus
``data.extra_paths``), one per file. Their windows are sampled together; the instruction tells the
tasks apart. ``sampling="windows"`` draws uniformly over windows, so a file with more or longer
demonstrations gives more of them; ``sampling="files"`` gives every file as many samples as the
largest one, each of its windows repeated evenly (1 or 2 times for files within 2x of the largest,
no randomness, so the resumable sampler still replays a killed run exactly).
What the policy is built from must agree across files, and is checked here rather than
discovered mid-training: the observation layout (``policy_overrides``) and the observation
adapter the evaluator rebuilds. Normalisation statistics are computed over the pooled arrays of
every file, exactly as one file holding all the demonstrations would give them; with
``instruction_std="within_file"`` the instruction embeddings' std is instead the spread within each
file (pooled over files, the mean stays pooled). Why: ``normalize_language`` scales each dimension
by its std, and across tasks the differences between the tasks' instructions dominate it, so the
differences that matter within a task (CookMeat's duration) shrink; within-file std keeps them at
the scale one task alone would give them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
from torch.utils.data import ConcatDataset

from ..run_config import FILE_SAMPLING_MODES, INSTRUCTION_STD_MODES
from .stats import MIN_STD, compute_stats


def _adapter_settings(dataset) -> Any:
    adapter = dataset.observation_adapter()
    return adapter.to_dict() if hasattr(adapter, "to_dict") else adapter


class MultiFileDataset(ConcatDataset):
    """``datasets[i]`` read from ``paths[i]``; item indices run through the files in order."""

    def __init__(self, datasets: Sequence, paths: Sequence[str | Path], *, sampling: str = "windows",
                 instruction_std: str = "pooled"):
        if len(datasets) != len(paths) or not datasets:
            raise ValueError(f"MultiFileDataset needs one dataset per path, got {len(datasets)} for {len(paths)}")
        if sampling not in FILE_SAMPLING_MODES:
            raise ValueError(f"MultiFileDataset: sampling must be one of {list(FILE_SAMPLING_MODES)}, got {sampling!r}")
        if instruction_std not in INSTRUCTION_STD_MODES:
            raise ValueError(f"MultiFileDataset: instruction_std must be one of {list(INSTRUCTION_STD_MODES)}, "
                             f"got {instruction_std!r}")
        self.sampling, self.instruction_std = sampling, instruction_std
        self.paths = [str(p) for p in paths]
        for name in ("policy_overrides", "stat_arrays"):
            lacking = [p for d, p in zip(datasets, self.paths) if not callable(getattr(d, name, None))]
            if lacking:
                raise TypeError(f"training on several files needs datasets with {name}(); those of {lacking} "
                                f"({type(datasets[0]).__name__}) have none")
        layouts = [dict(d.policy_overrides()) for d in datasets]
        for path, layout in zip(self.paths[1:], layouts[1:]):
            differ = sorted(k for k in set(layouts[0]) | set(layout) if layouts[0].get(k) != layout.get(k))
            if differ:
                detail = "; ".join(f"{k}: {layouts[0].get(k)!r} in {self.paths[0]}, {layout.get(k)!r} in {path}"
                                   for k in differ)
                raise ValueError(f"data.extra_paths: {path} has another observation layout than data.path ({detail}); "
                                 "one policy reads one layout: collect the files with the same robot, cameras, "
                                 "camera size and encoder")
        adapters = [_adapter_settings(d) for d in datasets] if callable(getattr(datasets[0], "observation_adapter",
                                                                                None)) else None
        if adapters is not None:
            for path, a in zip(self.paths[1:], adapters[1:]):
                if a != adapters[0]:
                    raise ValueError(f"data.extra_paths: {path} is read with other observation inputs than "
                                     f"{self.paths[0]} ({a} against {adapters[0]}): give every file the same state "
                                     "keys and cameras")
        super().__init__(datasets)
        self._layout = layouts[0]
        self._stats: dict | None = None
        self._samples = None  # sample index -> window index; None: the identity ("windows")
        if sampling == "files":
            sizes = [len(d) for d in datasets]
            if min(sizes) == 0:
                empty = [p for p, n in zip(self.paths, sizes) if n == 0]
                raise ValueError(f"data.file_sampling=files: {empty} give no windows to sample")
            most = max(sizes)
            starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
            # window k of a file of n windows appears floor-evenly among `most` draws: each once or more
            self._samples = np.concatenate([s + (np.arange(most) * n) // most for s, n in zip(starts, sizes)])

    def __len__(self) -> int:
        return super().__len__() if self._samples is None else len(self._samples)

    def __getitem__(self, index: int):
        return super().__getitem__(self._window_index(index))

    def _window_index(self, index: int) -> int:
        n = len(self)
        i = int(index) + (n if int(index) < 0 else 0)
        if not 0 <= i < n:
            raise IndexError(f"sample index {index} out of range for {n} samples")
        return i if self._samples is None else int(self._samples[i])

    def policy_overrides(self) -> dict[str, Any]:
        return dict(self._layout)

    def observation_adapter(self):
        return self.datasets[0].observation_adapter()

    def stat_arrays(self) -> dict[str, list[np.ndarray]]:
        per_file = [d.stat_arrays() for d in self.datasets]
        return {k: [a[k] for a in per_file] for k in per_file[0]}

    @property
    def stats(self) -> dict[str, dict]:
        """Statistics over every file's control steps (and one instruction per demo) together."""
        if self._stats is None:
            arrays = self.stat_arrays()
            self._stats = compute_stats(arrays)
            if self.instruction_std == "within_file" and "task" in arrays:
                self._stats["task"]["std"] = within_file_std(arrays["task"]).tolist()
        return self._stats

    def window(self, index: int) -> tuple[str, str, int]:
        """(file, demo key, control step t) where sample ``index`` ends (with ``sampling="files"``
        a window may be the sample of several indices)."""
        i = self._window_index(index)
        f = int(np.searchsorted(self.cumulative_sizes, i, side="right"))
        start = self.cumulative_sizes[f - 1] if f else 0
        return (self.paths[f], *self.datasets[f].window(i - start))

    def windows_per_file(self) -> dict[str, int]:
        return {p: len(d) for p, d in zip(self.paths, self.datasets)}

    def samples_per_file(self) -> dict[str, int]:
        """How many of the len(self) samples each file gives (its windows, or the largest file's count)."""
        if self._samples is None:
            return self.windows_per_file()
        most = max(len(d) for d in self.datasets)
        return {p: most for p in self.paths}

    def close(self) -> None:
        for d in self.datasets:
            if callable(getattr(d, "close", None)):
                d.close()

    def __repr__(self) -> str:
        return f"MultiFileDataset({', '.join(repr(d) for d in self.datasets)})"


def within_file_std(groups: Sequence[np.ndarray]) -> np.ndarray:
    """Per-dimension std of ``groups`` (one (n_i, D) array per file) about each group's own mean, pooled
    over groups: sqrt(sum_i sum_k (x_ik - mean_i)^2 / sum_i n_i). Dimensions that vary within no file
    get std 1, as :func:`compute_stats` does for constant dimensions."""
    rows = [np.asarray(g, dtype=np.float64).reshape(len(g), -1) for g in groups]
    count = sum(len(r) for r in rows)
    if count == 0:
        raise ValueError("within_file_std: no samples")
    squares = sum(((r - r.mean(0)) ** 2).sum(0) for r in rows if len(r))
    std = np.sqrt(squares / count)
    return np.where(std < MIN_STD, 1.0, std)
