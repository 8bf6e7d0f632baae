"""The long-history sampler: windows of up to n memory steps over demonstrations.

``HistoryDataset`` is a map-style ``torch.utils.data.Dataset``. Item i is a window that ends
at one control step t of one demo (every control step, or every ``window_stride``-th, so
windows start anywhere, mid-episode included; or, with ``windows="cover"``, the few windows
that cover every step once or twice, see ``cover_window_ends``). With T = ``memory_steps`` and
s = ``memory_stride`` its memory steps sit at control steps

    t_j = t - (T-1-j)*s,   j = 0..T-1        (t_{T-1} = t)

Steps before the episode start (t_j < 0) are padding: ``observation.state_is_pad`` True and
every value zero. Keys (no batch dim):

- ``observation.state`` (T, Dp) float32: ``state_keys`` concatenated in order. Default: every
  non-image obs key with one value vector per step, sorted by name (``.state_keys``).
- ``observation.features.<cam>`` (T, K, D) float32 from the frozen-feature cache when
  ``encoder_id`` is given (built if missing, via ``prism.data.features``; a stale cache raises
  ``StaleCacheError`` unless ``rebuild_cache=True``), else ``observation.images.<cam>``
  (T, 3, H, W) uint8.
- ``action`` (T, H, Da): ``actions[t_j : t_j + H]`` at control rate; past the episode end the
  last action is repeated and ``action_is_pad`` (T, H) is True. Padded steps: zeros, all pad.
  The action executed at memory step j is ``action[j, 0]``. With ``supervise_from_handover``
  also ``action_is_context`` (T, H) bool: actions that were executed (so they are history, not
  padding) but are not training targets (a driver's, before the expert took over); at those steps
  ``action`` (and ``observation.previous_action``) is the file's ``executed_actions``, what the
  driver did, not the label recorded beside it.
- ``observation.timestep`` (T,) long: memory-step index from the episode start, ``t_j // s``
  (0 for padded steps).
- ``observation.previous_action`` (Da,) = ``actions[t_0 - s]``, the action executed at the
  memory step before the window's first, with ``observation.previous_action_is_pad`` () bool.
- ``task`` (text_dim,) float32: the instruction embedding (``prism.encoders.text``), computed
  once per distinct instruction.

Memory: low-dim arrays (actions, proprio: ~1% of a dataset) are held in RAM; features or
frames are read lazily per window with one strided h5py read per camera, through one file
handle per process (re-opened after fork, so DataLoader workers are safe). ``in_memory=True``
loads features/frames into RAM too.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from .features import IMAGE_SUFFIX, FeatureCache, open_demo_file, dataset_cameras, open_feature_cache
from .observation_adapter import COORDS_KEY, COORDS_PAD_KEY, ObservationAdapter, concat_state
from .stats import compute_stats, save_stats


def _positive_int(name: str, value: Any) -> int:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
        raise ValueError(f"HistoryDataset: {name} must be a positive integer, got {value!r}")
    return int(value)


def default_state_keys(demo_file, demo: str) -> list[str]:
    """Every non-image obs key holding one value vector per step, sorted. Privileged object coordinates
    (``remembench collect --object-coords``) are batch keys of their own, never part of the state."""
    keys = []
    for k in demo_file.obs_keys:
        if k.endswith(IMAGE_SUFFIX) or k in (COORDS_KEY, COORDS_PAD_KEY):
            continue
        row = np.asarray(demo_file.obs(demo, k, slice(0, 1)))
        if row.ndim <= 2 and np.issubdtype(row.dtype, np.number):
            keys.append(k)
    return sorted(keys)


def _front_padded(rows: np.ndarray, pads: int, dtype) -> np.ndarray:
    """``rows`` as ``dtype`` with ``pads`` zero rows in front (one copy, no zero-fill of the rest)."""
    if pads == 0:
        return rows.astype(dtype, copy=rows.dtype != dtype)
    out = np.empty((pads + len(rows), *rows.shape[1:]), dtype)
    out[:pads] = 0
    out[pads:] = rows
    return out


WINDOW_MODES = ("every-step", "cover")


def cover_window_ends(length: int, memory_steps: int, memory_stride: int) -> np.ndarray:
    """End steps of the fewest windows that supervise every control step of a demo, each step
    with at least T/2 memory steps of history (or all of it, near the start).

    For each stride phase r the last window ends at the demo's last step of that phase; earlier
    ones end half a window (T*s/2 control steps) before the previous one, until a window reaches
    the demo's start. A demo shorter than the window thus gives s windows, one per phase, each the
    whole demo: no window is mostly start padding and late steps weigh as much as early ones
    (with "every-step" windows, a step near the end of a short demo is in few windows and a step
    near its start in all of them)."""
    T, s = memory_steps, memory_stride
    hop = max(s, (T // 2) * s)
    ends = []
    for r in range(min(s, length)):
        e = length - 1 - r
        while e >= 0:
            ends.append(e)
            if e - (T - 1) * s <= 0:  # this window already starts at (or before) the demo's start
                break
            e -= hop
    return np.array(sorted(ends), dtype=np.int64)


class HistoryDataset(Dataset):
    """Windows of ``memory_steps`` memory steps (stride ``memory_stride``) with H-step chunk targets.

    Beyond the documented contract: ``cache_dir`` (where the feature cache lives, default
    ``<dataset>.features/``) and ``rebuild_cache`` (rebuild a stale cache instead of raising).
    ``text_encoder`` ("hash", "minilm", "auto"; None: the process default, see
    ``prism.encoders.text``) picks the instruction embedding; afterwards the attribute
    ``text_encoder`` holds its id. ``demos`` (demo keys) reads only those demonstrations, in the
    file's order, statistics included (a training/validation split). ``window(i)`` says where
    window i ends. ``memory_labels`` adds ``memory_class`` (the episode's ReMemBench memory class,
    ``ep_meta['memory_class']``) to every item, for PolicyConfig.memory_label_weight: a privileged
    diagnostic label, never an observation. ``final_states`` adds ``final_state`` (the episode's last
    proprio state, as ``observation.state`` holds it) for PolicyConfig.final_state_weight.
    ``supervise_from_handover`` supervises only the control steps from each episode's
    ``ep_meta['handover_step']`` on (``prism dagger`` episodes: where the expert acted, HG-DAgger's
    rule): the driver's steps stay in memory as context (their executed actions, the file's
    ``executed_actions``, feed the next step as its previous action) and are marked in
    ``action_is_context`` (T, H), which the loss leaves out; windows with no supervised step at all
    are dropped. Episodes without a handover step (expert demonstrations) are supervised throughout.
    """

    def __init__(self, path: str | Path, *, encoder_id: str | None = None, memory_steps: int,
                 memory_stride: int = 1, chunk_size: int = 32, state_keys: list[str] | None = None,
                 cameras: list[str] | None = None, text_dim: int = 384, in_memory: bool = False,
                 window_stride: int = 1, windows: str = "every-step", cache_dir: str | Path | None = None,
                 rebuild_cache: bool = False, text_encoder: str | None = None, demos: list[str] | None = None,
                 memory_labels: bool = False, final_states: bool = False, supervise_from_handover: bool = False):
        self.path = Path(path)
        self.encoder_id = encoder_id
        self.memory_steps = _positive_int("memory_steps", memory_steps)
        self.memory_stride = _positive_int("memory_stride", memory_stride)
        self.chunk_size = _positive_int("chunk_size", chunk_size)
        self.window_stride = _positive_int("window_stride", window_stride)
        if windows not in WINDOW_MODES:
            raise ValueError(f"HistoryDataset: windows must be one of {list(WINDOW_MODES)}, got {windows!r}")
        self.windows = windows
        self.text_dim = _positive_int("text_dim", text_dim)
        self.in_memory = bool(in_memory)
        if not self.path.is_file():
            raise FileNotFoundError(f"dataset {self.path} not found")

        with open_demo_file(self.path) as f:
            self.demo_keys = list(f.demo_keys)
            if not self.demo_keys:
                raise ValueError(f"{self.path} holds no demos (data/demo_*)")
            if demos is not None:
                unknown = sorted(set(demos) - set(self.demo_keys))
                if unknown:
                    raise ValueError(f"{self.path}: demos {unknown[:5]} are not in the file (it holds "
                                     f"{len(self.demo_keys)} demos, {self.demo_keys[0]} ... {self.demo_keys[-1]})")
                wanted = set(demos)
                self.demo_keys = [d for d in self.demo_keys if d in wanted]
                if not self.demo_keys:
                    raise ValueError(f"{self.path}: demos=[] selects no demonstration")
            present = dataset_cameras(f.obs_keys)
            self.cameras = list(cameras) if cameras is not None else present
            missing = [c for c in self.cameras if c not in present]
            if missing:
                raise ValueError(f"{self.path}: cameras {missing} not found (no obs key "
                                 f"{[c + IMAGE_SUFFIX for c in missing]}); cameras present: {present}")
            self.state_keys = list(state_keys) if state_keys is not None else default_state_keys(f, self.demo_keys[0])
            bad = [k for k in self.state_keys if k not in f.obs_keys]
            if bad:
                raise ValueError(f"{self.path}: state_keys {bad} are not obs keys; obs keys: {f.obs_keys}")
            self._load_lowdim(f)
            instructions = [f.instruction(d) for d in self.demo_keys]
            self._memory_class, self._memory_class_count = (self._read_memory_classes(f) if memory_labels
                                                            else (None, None))
            if final_states and not self.state_dim:
                raise ValueError(f"{self.path}: final_states needs proprio state keys (the episode's last state is "
                                 "the target), but state_keys selects none")
            self.final_states = bool(final_states)
            # first supervised control step per demo (0: every step)
            self._supervised_from = (np.array([int(f.ep_meta(d).get("handover_step", 0)) for d in self.demo_keys],
                                              dtype=np.int64) if supervise_from_handover else None)
            if self._supervised_from is not None:
                self._driven_steps_hold_executed_actions(f)
            dataset_hash = f.content_hash() if encoder_id is not None else None
            self._image_shape = None
            if encoder_id is None and self.cameras:
                self._image_shape = tuple(np.asarray(f.obs(self.demo_keys[0], self.cameras[0] + IMAGE_SUFFIX,
                                                           slice(0, 1))).shape[1:])
        self.instructions = instructions
        from ..encoders.text import encode_instructions, text_encoder_id

        unique = sorted(set(instructions))
        self._task_embeddings = encode_instructions(unique, dim=self.text_dim, encoder=text_encoder)
        self._demo_task = np.array([unique.index(s) for s in instructions], dtype=np.int64)
        self.text_encoder = text_encoder_id(self.text_dim, text_encoder)

        self._cache: FeatureCache | None = None
        self.tokens_per_camera: int | None = None
        self.feature_dim: int | None = None
        if encoder_id is not None and self.cameras:
            self._cache = open_feature_cache(self.path, encoder_id, self.cameras, cache_dir,
                                             rebuild=rebuild_cache, dataset_hash=dataset_hash)
            self.tokens_per_camera, self.feature_dim = self._cache.num_tokens, self._cache.feature_dim
            for d, n in zip(self.demo_keys, self._lengths):
                if d not in self._cache.demo_keys or self._cache.num_samples(d) != n:
                    raise ValueError(f"feature cache {self._cache.path} does not match {self.path} at {d}; "
                                     f"rebuild it (rebuild_cache=True or prism cache-features)")
            self._cache.close()
        self._resident: dict[tuple[int, str], np.ndarray] | None = None
        if self.in_memory:
            self._resident = self._load_resident()
        self._demo_file = None
        self._demo_pid = -1

        if windows == "cover":
            starts = [cover_window_ends(int(n), self.memory_steps, self.memory_stride) for n in self._lengths]
        else:
            starts = [np.arange(0, n, self.window_stride, dtype=np.int64) for n in self._lengths]
        if self._supervised_from is not None:
            # a window whose every chunk ends before the handover has no target: it would only take a batch slot
            starts = [s[(s + self.chunk_size - 1 >= k) & (k < n)]
                      for s, k, n in zip(starts, self._supervised_from, self._lengths)]
            if not sum(len(s) for s in starts):
                raise ValueError(f"{self.path}: supervise_from_handover leaves no supervised step (every "
                                 "episode's handover_step is at or after its end: the driver finished them all)")
        self._win_demo = np.concatenate([np.full(len(s), i, np.int64) for i, s in enumerate(starts)])
        self._win_t = np.concatenate(starts)
        self._stats: dict | None = None

    # ------------------------------------------------------------------------ loading --
    def _load_lowdim(self, f) -> None:
        states, actions, lengths, coords, coords_pad = [], [], [], [], []
        with_coords = COORDS_KEY in f.obs_keys
        for d in self.demo_keys:
            a = np.asarray(f.actions(d), dtype=np.float32)
            if a.ndim != 2:
                raise ValueError(f"{self.path}: {d}/actions has shape {a.shape}, expected (N, action_dim)")
            if actions and a.shape[1] != actions[0].shape[1]:
                raise ValueError(f"{self.path}: {d}/actions has {a.shape[1]} dims, {self.demo_keys[0]} has "
                                 f"{actions[0].shape[1]}")
            n = len(a)
            values = {k: np.asarray(f.obs(d, k)) for k in self.state_keys}
            for k, v in values.items():
                if len(v) != n:
                    raise ValueError(f"{self.path}: {d}/obs/{k} has {len(v)} rows but {d}/actions has {n}")
            states.append(concat_state(values, self.state_keys, n))
            if with_coords:
                c = np.asarray(f.obs(d, COORDS_KEY), dtype=np.float32)
                if c.ndim != 3 or c.shape[0] != n or c.shape[2] != 2:
                    raise ValueError(f"{self.path}: {d}/obs/{COORDS_KEY} has shape {c.shape}, expected "
                                     f"({n}, num_objects, 2)")
                if coords and c.shape[1] != coords[0].shape[1]:
                    raise ValueError(f"{self.path}: {d} has {c.shape[1]} objects' coordinates, "
                                     f"{self.demo_keys[0]} has {coords[0].shape[1]}")
                pad = (np.asarray(f.obs(d, COORDS_PAD_KEY)).astype(bool) if COORDS_PAD_KEY in f.obs_keys
                       else np.zeros(c.shape[:2], bool))
                coords.append(c)
                coords_pad.append(pad.reshape(c.shape[:2]))
            actions.append(a)
            lengths.append(n)
            if n == 0:
                warnings.warn(f"{self.path}: {d} is empty; it gives no windows", RuntimeWarning, stacklevel=3)
        self._lengths = np.array(lengths, dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(self._lengths)])
        self._state = np.concatenate(states) if states else np.zeros((0, 0), np.float32)
        self._actions = np.concatenate(actions)
        self.state_dim = int(self._state.shape[1])
        self.action_dim = int(self._actions.shape[1])
        self._coords = np.concatenate(coords) if with_coords else None
        self._coords_pad = np.concatenate(coords_pad) if with_coords else None
        self.num_objects = int(self._coords.shape[1]) if with_coords else None

    def _driven_steps_hold_executed_actions(self, f) -> None:
        """Before the handover the file's labels are the expert's (a plan running beside the driver),
        but what the policy must remember is what the driver did: those steps are history only (never
        targets, outside the statistics), so their rows hold ``executed_actions``, which the
        previous-action input and the context entries of ``action`` then read."""
        unrecorded = []
        for i, d in enumerate(self.demo_keys):
            k, off = min(int(self._supervised_from[i]), int(self._lengths[i])), int(self._offsets[i])
            if k <= 0:
                continue
            executed = f.executed_actions(d)
            if executed is None:
                unrecorded.append(d)
                continue
            if executed.shape != (int(self._lengths[i]), self.action_dim):
                raise ValueError(f"{self.path}: {d}/executed_actions has shape {executed.shape}, its actions "
                                 f"{(int(self._lengths[i]), self.action_dim)}; the file was written incorrectly")
            self._actions[off:off + k] = executed[:k]
        if unrecorded:  # one warning per file, not one per demo
            warnings.warn(f"{self.path}: {len(unrecorded)} demos ({', '.join(unrecorded[:3])}"
                          f"{', ...' if len(unrecorded) > 3 else ''}) have a handover_step but no executed_actions; "
                          "their driven steps' history is the recorded labels", RuntimeWarning, stacklevel=3)

    def _read_memory_classes(self, f) -> tuple[np.ndarray, int]:
        """Each demo's memory class, and how many classes there are: ep_meta['num_choices'] where the
        demos record it (else one more than the largest class seen, for files collected before it was)."""
        classes, counts = [], set()
        for d in self.demo_keys:
            meta = f.ep_meta(d)
            value = meta.get("memory_class")
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{self.path}: {d} has no memory label (ep_meta['memory_class'] is {value!r}); "
                                 "data.memory_labels needs demonstrations collected by `remembench collect`, "
                                 "which records each episode's memory class")
            classes.append(int(value))
            counts.add(meta.get("num_choices"))
        counts.discard(None)
        if len(counts) > 1:
            raise ValueError(f"{self.path}: demonstrations disagree on the number of memory classes "
                             f"(ep_meta['num_choices'] {sorted(counts)}); train on one task per file")
        count = max(2, int(counts.pop()) if counts else max(classes) + 1)
        if max(classes) >= count:
            raise ValueError(f"{self.path}: memory class {max(classes)} is out of range for "
                             f"ep_meta['num_choices'] = {count}")
        return np.array(classes, dtype=np.int64), count

    def _load_resident(self) -> dict[tuple[int, str], np.ndarray]:
        out = {}
        if self._cache is not None:
            for i, d in enumerate(self.demo_keys):
                for cam in self.cameras:
                    out[(i, cam)] = self._cache.features(d, cam)
            self._cache.close()
        elif self.cameras:
            with open_demo_file(self.path) as f:
                for i, d in enumerate(self.demo_keys):
                    for cam in self.cameras:
                        out[(i, cam)] = np.asarray(f.obs(d, cam + IMAGE_SUFFIX))
        return out

    def _frames(self, demo_i: int, cam: str, index: slice) -> np.ndarray:
        if self._resident is not None:
            return self._resident[(demo_i, cam)][index]
        if self._cache is not None:
            return self._cache.features(self.demo_keys[demo_i], cam, index)
        if self._demo_file is None or self._demo_pid != os.getpid():
            self._demo_file = open_demo_file(self.path)  # one handle per (worker) process
            self._demo_pid = os.getpid()
        return np.asarray(self._demo_file.obs(self.demo_keys[demo_i], cam + IMAGE_SUFFIX, index))

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.update(_demo_file=None, _demo_pid=-1)  # h5py handles never cross processes
        return state

    def close(self) -> None:
        if self._demo_file is not None and self._demo_pid == os.getpid():
            self._demo_file.close()
        self._demo_file = None
        if self._cache is not None:
            self._cache.close()

    # ------------------------------------------------------------------------ windows --
    def __len__(self) -> int:
        return len(self._win_t)

    def window(self, index: int) -> tuple[str, int]:
        """(demo key, control step t) where window ``index`` ends."""
        i = self._check_index(index)
        return self.demo_keys[int(self._win_demo[i])], int(self._win_t[i])

    def _check_index(self, index: int) -> int:
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"window index {index} out of range for {n} windows")
        return i

    def memory_steps_of(self, t: int) -> np.ndarray:
        """Control steps t_j of the window ending at t (negative = padding)."""
        s, T = self.memory_stride, self.memory_steps
        return t - s * np.arange(T - 1, -1, -1, dtype=np.int64)

    def __getitem__(self, index: int) -> dict[str, Any]:
        i = self._check_index(index)
        d, t = int(self._win_demo[i]), int(self._win_t[i])
        T, s, H = self.memory_steps, self.memory_stride, self.chunk_size
        n, off = int(self._lengths[d]), int(self._offsets[d])
        tj = self.memory_steps_of(t)
        pads = max(0, T - 1 - t // s)          # memory steps before the episode start
        real = tj[pads:]
        state_is_pad = np.zeros(T, dtype=bool)
        state_is_pad[:pads] = True

        state = np.zeros((T, self.state_dim), np.float32)
        state[pads:] = self._state[off + real]

        chunk = tj[:, None] + np.arange(H)[None]                       # (T, H) control steps
        action_is_pad = (chunk >= n) | state_is_pad[:, None]
        action = self._actions[off + np.clip(chunk, 0, n - 1)]          # repeats the last action at the end
        action[state_is_pad] = 0.0

        timestep = np.where(state_is_pad, 0, tj // s)
        prev_t = int(tj[0]) - s
        if prev_t >= 0:
            previous_action, previous_pad = self._actions[off + prev_t].copy(), False
        else:
            previous_action, previous_pad = np.zeros(self.action_dim, np.float32), True

        item: dict[str, Any] = {
            "observation.state": torch.from_numpy(state),
            "observation.state_is_pad": torch.from_numpy(state_is_pad),
            "action": torch.from_numpy(action),
            "action_is_pad": torch.from_numpy(action_is_pad),
            **({} if self._supervised_from is None else  # the driver's steps: executed, but not targets
               {"action_is_context": torch.from_numpy((chunk < self._supervised_from[d]) & ~action_is_pad)}),
            "observation.timestep": torch.from_numpy(timestep.astype(np.int64)),
            "observation.previous_action": torch.from_numpy(previous_action),
            "observation.previous_action_is_pad": torch.tensor(previous_pad),
            "task": self._task_embeddings[int(self._demo_task[d])].clone(),
        }
        if self._memory_class is not None:
            item["memory_class"] = torch.tensor(int(self._memory_class[d]))
        if self.final_states:
            item["final_state"] = torch.from_numpy(self._state[off + n - 1].copy())
        if self._coords is not None:  # padding steps: zeros, every object marked missing
            coords = np.zeros((T, self.num_objects, 2), np.float32)
            coords[pads:] = self._coords[off + real]
            coords_pad = np.ones((T, self.num_objects), bool)
            coords_pad[pads:] = self._coords_pad[off + real]
            item["observation.object_coords"] = torch.from_numpy(coords)
            item["observation.object_coords_is_pad"] = torch.from_numpy(coords_pad)
        rows = slice(int(real[0]), t + 1, s)
        for cam in self.cameras:
            frames = self._frames(d, cam, rows)
            if self._cache is not None:
                out = _front_padded(frames, pads, np.float32)
                item[f"observation.features.{cam}"] = torch.from_numpy(out)
            else:
                out = _front_padded(frames, pads, np.uint8)
                item[f"observation.images.{cam}"] = torch.from_numpy(np.ascontiguousarray(out.transpose(0, 3, 1, 2)))
        return item

    # ------------------------------------------------------------------------ metadata --
    @property
    def stats(self) -> dict[str, dict]:
        """Normalisation statistics over every control step of the dataset (computed once)."""
        if self._stats is None:
            self._stats = compute_stats(self.stat_arrays())
        return self._stats

    def stat_arrays(self) -> dict[str, np.ndarray]:
        """The arrays :attr:`stats` summarises: every control step's proprio state and action, and
        one instruction embedding per demo (a multi-file dataset pools them before summarising).
        With ``supervise_from_handover`` the actions are the targets only: the labels recorded
        while a driver acted are never trained on and would skew the action scale."""
        arrays = {"observation.state": self._state} if self.state_dim else {}
        arrays["action"] = self._actions
        if self._supervised_from is not None:
            step = np.arange(len(self._actions)) - np.repeat(self._offsets[:-1], self._lengths)
            arrays["action"] = self._actions[step >= np.repeat(self._supervised_from, self._lengths)]
        arrays["task"] = self._task_embeddings.numpy()[self._demo_task]  # the instruction each demo was recorded with
        return arrays

    def save_stats(self, path: str | Path) -> Path:
        return save_stats(self.stats, path)

    @property
    def image_size(self) -> int | None:
        if self._image_shape is None or self._image_shape[0] != self._image_shape[1]:
            return None
        return int(self._image_shape[0])

    def policy_overrides(self) -> dict[str, Any]:
        """The PolicyConfig fields this data determines (pass them to ``make_policy``)."""
        out: dict[str, Any] = {"state_dim": self.state_dim, "action_dim": self.action_dim,
                               "cameras": tuple(self.cameras), "memory_steps": self.memory_steps,
                               "chunk_size": self.chunk_size, "text_dim": self.text_dim}
        if self._cache is not None:
            out.update(tokens_per_camera=self.tokens_per_camera, feature_dim=self.feature_dim)
        elif self.image_size is not None:
            out["image_size"] = self.image_size
        if self.num_objects is not None:
            out["num_objects"] = self.num_objects
        if self._memory_class is not None:
            out["memory_classes"] = self._memory_class_count
        return out

    def observation_adapter(self) -> ObservationAdapter:
        """The adapter that turns live env observations into this dataset's per-step inputs."""
        return ObservationAdapter(state_keys=list(self.state_keys), cameras=list(self.cameras),
                                  encoder_id=self.encoder_id if self.cameras else None,
                                  text_encoder=self.text_encoder, text_dim=self.text_dim,
                                  object_coords=self.num_objects is not None)

    def __repr__(self) -> str:
        return (f"HistoryDataset({self.path.name}: {len(self.demo_keys)} demos, {len(self)} windows, "
                f"T={self.memory_steps}, stride={self.memory_stride}, H={self.chunk_size}, "
                f"state_dim={self.state_dim}, action_dim={self.action_dim}, cameras={self.cameras}, "
                f"encoder={self.encoder_id})")
