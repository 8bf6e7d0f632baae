"""Loading encoder weights from local files, without ever unpickling code.

``.safetensors`` files are read with safetensors; ``.pth`` / ``.pt`` / ``.bin`` with
``torch.load(weights_only=True)`` (tensors and plain containers only). Checkpoints that wrap
the state dict (``{"state_dict": ...}``, ``{"model": ...}``) and DataParallel / Lightning
prefixes (``module.``, ``model.``) are unwrapped, so torchvision and timm files load as is.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch
from torch import Tensor, nn

WEIGHT_SUFFIXES = (".safetensors", ".pth", ".pt", ".bin", ".ckpt")


class WeightsError(ValueError):
    """A weights file that is missing, unreadable or does not fit the architecture."""


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def load_state_dict_file(path: str | Path) -> dict[str, Tensor]:
    """A flat ``{name: tensor}`` dict from a local weights file."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file {path} not found; give the path of a local "
                           f"{'/'.join(WEIGHT_SUFFIXES)} file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(path))
    elif path.suffix in WEIGHT_SUFFIXES:
        try:
            state = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as e:  # pickled code or a corrupt file
            raise WeightsError(f"cannot load {path} with torch.load(weights_only=True): {e}. "
                               "Only plain state dicts are accepted; re-save it with "
                               "torch.save(model.state_dict(), path) or as .safetensors") from e
    else:
        raise WeightsError(f"weights file {path} has suffix {path.suffix!r}; expected one of {WEIGHT_SUFFIXES}")
    for wrapper in ("state_dict", "model", "model_state_dict"):
        if isinstance(state, dict) and wrapper in state and isinstance(state[wrapper], dict):
            state = state[wrapper]
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise WeightsError(f"{path} does not hold a flat state dict of tensors")
    return {_strip_prefix(k): v for k, v in state.items()}


def _strip_prefix(name: str) -> str:
    for prefix in ("module.", "model."):
        if name.startswith(prefix):
            name = name[len(prefix):]
    return name


def load_into(module: nn.Module, state: dict[str, Tensor], source: str, ignore_prefixes: tuple[str, ...] = ()) -> None:
    """Load ``state`` into ``module`` strictly (except keys under ``ignore_prefixes``, e.g. a
    classifier head), with an error that names the missing/unexpected/mis-shaped keys."""
    state = {k: v for k, v in state.items() if not k.startswith(ignore_prefixes)}
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    bad_shape = [f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                 for k in sorted(set(own) & set(state)) if own[k].shape != state[k].shape]
    if missing or unexpected or bad_shape:
        raise WeightsError(f"weights in {source} do not fit {type(module).__name__}: "
                           f"missing {missing[:6]}{'...' if len(missing) > 6 else ''}, "
                           f"unexpected {unexpected[:6]}{'...' if len(unexpected) > 6 else ''}, "
                           f"wrong shape {bad_shape[:4]}")
    module.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()}, strict=True)
