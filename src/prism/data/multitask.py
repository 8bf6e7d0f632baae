"""Several demonstration files read as one training set: one policy for several tasks.

``MultiFileDataset`` concatenates datasets built with the same arguments (``data.path`` plus
``data.extra_paths``), one per file. Their windows are sampled together (uniformly over windows,
so a file with longer demonstrations gives more of them); the instruction tells the tasks apart.
What the policy is built from must agree across files, and is checked here rather than
discovered mid-training: the observation layout (``policy_overrides``) and the observation
adapter the evaluator rebuilds. Normalisation statistics are computed over the pooled arrays of
every file, exactly as one file holding all the demonstrations would give them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
from torch.utils.data import ConcatDataset

from .stats import compute_stats


def _adapter_settings(dataset) -> Any:
    adapter = dataset.observation_adapter()
    return adapter.to_dict() if hasattr(adapter, "to_dict") else adapter


class MultiFileDataset(ConcatDataset):
    """``datasets[i]`` read from ``paths[i]``; item indices run through the files in order."""

    def __init__(self, datasets: Sequence, paths: Sequence[str | Path]):
        if len(datasets) != len(paths) or not datasets:
            raise ValueError(f"MultiFileDataset needs one dataset per path, got {len(datasets)} for {len(paths)}")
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
            self._stats = compute_stats(self.stat_arrays())
        return self._stats

    def window(self, index: int) -> tuple[str, str, int]:
        """(file, demo key, control step t) where window ``index`` ends."""
        n = len(self)
        i = int(index) + (n if int(index) < 0 else 0)
        if not 0 <= i < n:
            raise IndexError(f"window index {index} out of range for {n} windows")
        f = int(np.searchsorted(self.cumulative_sizes, i, side="right"))
        start = self.cumulative_sizes[f - 1] if f else 0
        return (self.paths[f], *self.datasets[f].window(i - start))

    def windows_per_file(self) -> dict[str, int]:
        return {p: len(d) for p, d in zip(self.paths, self.datasets)}

    def close(self) -> None:
        for d in self.datasets:
            if callable(getattr(d, "close", None)):
                d.close()

    def __repr__(self) -> str:
        return f"MultiFileDataset({', '.join(repr(d) for d in self.datasets)})"
