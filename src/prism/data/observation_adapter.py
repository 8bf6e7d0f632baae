"""Live environment observations -> per-step policy inputs, exactly as the sampler builds them.

The closed-loop evaluator uses :class:`ObservationAdapter` so that evaluation inputs match
training inputs: the same proprio keys concatenated in the same saved order (float32), and
camera tokens from the same frozen encoder, rounded through float16 like the feature cache.
Its settings are saved as JSON with a trained policy (``observation_adapter.json``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from .features import IMAGE_SUFFIX

ADAPTER_FILE = "observation_adapter.json"
COORDS_KEY, COORDS_PAD_KEY = "object_coords", "object_coords_is_pad"  # env observation keys (remembench)


def concat_state(values: Mapping[str, np.ndarray], keys: Sequence[str], n: int) -> np.ndarray:
    """Concatenate per-key arrays (n, d_k) (or (n,) scalars) along the last axis in ``keys`` order, float32."""
    parts = [np.asarray(values[k], dtype=np.float32).reshape(n, -1) for k in keys]
    return np.concatenate(parts, axis=-1) if parts else np.zeros((n, 0), np.float32)


@dataclass
class ObservationAdapter:
    """``adapter(obs) -> {"observation.state": (B,Dp), "observation.features.<cam>": (B,K,D) |
    "observation.images.<cam>": (B,3,H,W) uint8, "task": (B, text_dim) embeddings}`` ("task" is
    the list of instruction strings when the adapter records no ``text_encoder``).

    ``obs`` is one env observation dict (docs/interfaces.md section 1), a dict of batched arrays
    (leading dim B, e.g. from a vector env) or a list of observation dicts.
    """

    state_keys: list[str]
    cameras: list[str]
    encoder_id: str | None = None
    feature_dtype: str = "float16"   # the cache stores float16; features are rounded the same way
    instruction_key: str = "instruction"
    # the instruction embedding the policy was trained with (prism.encoders.text.text_encoder_id):
    # live instructions are embedded with it, whatever this process's default encoder is
    # (None: the instruction strings are passed on and the policy embeds them itself)
    text_encoder: str | None = None
    text_dim: int | None = None
    # the policy reads privileged object coordinates: the env must be made with object_coords=True
    object_coords: bool = False
    _encoder: Any = field(default=None, repr=False, compare=False)
    _text_checked: bool = field(default=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.state_keys, self.cameras = list(self.state_keys), list(self.cameras)
        if self.feature_dtype not in ("float16", "float32"):
            raise ValueError(f"ObservationAdapter.feature_dtype must be 'float16' or 'float32', got {self.feature_dtype!r}")
        if any(c.endswith(IMAGE_SUFFIX) for c in self.cameras):
            raise ValueError(f"ObservationAdapter.cameras are camera names without '{IMAGE_SUFFIX}', got {self.cameras}")

    @property
    def encoder(self):
        if self._encoder is None and self.encoder_id is not None:
            from ..encoders.frozen import load_frozen_encoder

            self._encoder = load_frozen_encoder(self.encoder_id)
        return self._encoder

    def with_encoder(self, encoder) -> "ObservationAdapter":
        if self.encoder_id is not None and encoder.id != self.encoder_id:
            raise ValueError(f"encoder {encoder.id!r} does not match the adapter's encoder_id {self.encoder_id!r}")
        self._encoder = encoder
        return self

    # ------------------------------------------------------------------------------------
    def _batched(self, obs: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> tuple[dict[str, Any], int]:
        if isinstance(obs, Sequence) and not isinstance(obs, (str, bytes)):
            if not obs:
                raise ValueError("ObservationAdapter got an empty list of observations")
            merged = {}
            for k in obs[0]:
                vals = [o[k] for o in obs]
                merged[k] = list(vals) if k == self.instruction_key else np.stack([np.asarray(v) for v in vals])
            return merged, len(obs)
        if not isinstance(obs, Mapping):
            raise TypeError(f"ObservationAdapter expects an observation dict or a list of them, got {type(obs).__name__}")
        probe = self.state_keys[0] if self.state_keys else (self.cameras[0] + IMAGE_SUFFIX if self.cameras else None)
        if probe is not None and probe in obs:
            single_ndim = 3 if probe.endswith(IMAGE_SUFFIX) else 1
            if np.asarray(obs[probe]).ndim <= single_ndim:  # one unbatched observation
                out = {k: (np.asarray(v)[None] if k != self.instruction_key else [v]) for k, v in obs.items()}
                return out, 1
        b = None
        for k, v in obs.items():
            if k != self.instruction_key:
                b = len(v)
                break
        return dict(obs), int(b or 1)

    def check_text_encoder(self) -> None:
        """Raise if this process cannot embed instructions the way the policy was trained."""
        if self._text_checked or self.text_encoder is None:
            return
        from ..encoders.text import encoder_of_id, text_encoder_id

        try:
            here = text_encoder_id(self.text_dim or 384, encoder_of_id(self.text_encoder))
        except (RuntimeError, ValueError) as e:
            raise RuntimeError(f"the policy was trained with instruction embeddings {self.text_encoder!r}, which "
                               f"this process cannot make: {e}") from e
        if here != self.text_encoder:
            raise RuntimeError(f"the policy was trained with instruction embeddings {self.text_encoder!r} but "
                               f"text_dim={self.text_dim} gives {here!r}: the saved adapter is inconsistent")
        self._text_checked = True

    def __call__(self, obs: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        self.check_text_encoder()
        batch, b = self._batched(obs)
        needed = list(self.state_keys) + [c + IMAGE_SUFFIX for c in self.cameras]
        if self.object_coords:
            needed += [COORDS_KEY, COORDS_PAD_KEY]
        missing = [k for k in needed if k not in batch]
        if self.object_coords and COORDS_KEY in missing:
            raise KeyError(f"observation lacks '{COORDS_KEY}': the policy reads object coordinates; make the env "
                           "with object_coords=True (the evaluator does so from the checkpoint)")
        if missing:
            raise KeyError(f"observation lacks {missing} (the policy was trained on state keys {self.state_keys} "
                           f"and cameras {self.cameras}); it has {sorted(batch)}. Make the env render these "
                           "cameras (render=True) or retrain with matching keys")
        out: dict[str, Any] = {
            "observation.state": torch.from_numpy(concat_state(batch, self.state_keys, b))}
        for cam in self.cameras:
            images = np.asarray(batch[cam + IMAGE_SUFFIX])
            if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
                raise ValueError(f"observation '{cam}{IMAGE_SUFFIX}' must be uint8 (B, H, W, 3), got "
                                 f"{images.dtype} {images.shape}")
            if self.encoder_id is None:
                out[f"observation.images.{cam}"] = torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2)))
            else:
                feats = self.encoder.encode(images)
                if self.feature_dtype == "float16":
                    feats = feats.half().float()
                out[f"observation.features.{cam}"] = feats
        if self.object_coords:
            out["observation.object_coords"] = torch.from_numpy(np.asarray(batch[COORDS_KEY], np.float32))
            out["observation.object_coords_is_pad"] = torch.from_numpy(np.asarray(batch[COORDS_PAD_KEY]).astype(bool))
        instr = batch.get(self.instruction_key)
        if instr is None:
            out["task"] = [""] * b
        else:
            instr = [instr] if isinstance(instr, str) else list(np.asarray(instr, dtype=object).reshape(-1))
            out["task"] = [str(s) for s in instr]
        if self.text_encoder is not None:
            from ..encoders.text import encode_instructions, encoder_of_id

            out["task"] = encode_instructions(out["task"], dim=self.text_dim or 384,
                                              encoder=encoder_of_id(self.text_encoder))
        return out

    # ------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("_encoder", None)
        d.pop("_text_checked", None)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ObservationAdapter":
        known = {"state_keys", "cameras", "encoder_id", "feature_dtype", "instruction_key", "text_encoder", "text_dim",
                 "object_coords"}
        unknown = sorted(set(data) - known)
        if unknown or "state_keys" not in data or "cameras" not in data:
            raise ValueError(f"observation adapter settings: unknown keys {unknown}, need state_keys and cameras; "
                             f"known keys: {sorted(known)}")
        return cls(**dict(data))

    def save(self, path: str | Path) -> Path:
        """Write the settings as JSON (``path`` is a file, or a folder that gets ``observation_adapter.json``)."""
        path = Path(path)
        if path.is_dir() or path.suffix != ".json":
            path.mkdir(parents=True, exist_ok=True)
            path = path / ADAPTER_FILE
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "ObservationAdapter":
        path = Path(path)
        if path.is_dir():
            path = path / ADAPTER_FILE
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: a trained policy folder stores its {ADAPTER_FILE}")
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path} is not valid JSON ({e})") from e
