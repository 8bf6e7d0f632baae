"""Trainer checkpoints: the policy folder plus optimiser, EMA, sampler position and RNG states.

    checkpoints/step_<N>/policy/               config.json + model.safetensors (+ observation_adapter.json)
    checkpoints/step_<N>/trainer_state.json    step, epoch, batch in epoch, optimiser hyper-parameters, RNG scalars
    checkpoints/step_<N>/trainer_state.safetensors  optimiser moments, EMA weights, RNG state tensors
    checkpoints/last                           text file naming the newest complete step folder

Nothing is pickled. A folder is written under a temporary name and renamed when complete,
then ``last`` is replaced atomically, so a run killed while saving resumes from the previous
complete checkpoint.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

STATE_JSON = "trainer_state.json"
STATE_TENSORS = "trainer_state.safetensors"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt or does not fit this run."""


@dataclass
class TrainerState:
    step: int = 0              # optimizer steps done
    epoch: int = 0             # epoch of the next batch
    batch_in_epoch: int = 0    # global batches of ``epoch`` already consumed
    world_size: int = 1
    ema_updates: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------- RNG states ---------
def capture_rng(augment_gen: torch.Generator) -> dict[str, Any]:
    """This process's RNG states: tensors under ``tensors``, JSON-able values under ``json``."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    tensors = {"torch": torch.get_rng_state(), "augment": augment_gen.get_state(),
               "numpy_keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64))}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        tensors["cuda"] = torch.cuda.get_rng_state()
    meta = {"numpy": [np_state[0], int(np_state[2]), int(np_state[3]), float(np_state[4])],
            "python": [py_state[0], list(py_state[1]), py_state[2]]}
    return {"tensors": tensors, "json": meta}


def restore_rng(state: dict[str, Any], augment_gen: torch.Generator) -> None:
    t, meta = state["tensors"], state["json"]
    torch.set_rng_state(t["torch"])
    augment_gen.set_state(t["augment"])
    if "cuda" in t and torch.cuda.is_available():
        torch.cuda.set_rng_state(t["cuda"])
    name, pos, has_gauss, cached = meta["numpy"]
    np.random.set_state((name, t["numpy_keys"].numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = meta["python"]
    random.setstate((version, tuple(internal), gauss))


# ---------------------------------------------------------------------- optimizer ----------
def _optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for idx, st in sd["state"].items():
        for key, value in st.items():
            if isinstance(value, Tensor):
                tensors[f"optim.{idx}.{key}"] = value.detach().contiguous().cpu()
            else:
                scalars[f"{idx}.{key}"] = value
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return tensors, {"param_groups": groups, "scalars": scalars}


def _optimizer_from_flat(opt: torch.optim.Optimizer, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if name.startswith("optim."):
            _, idx, key = name.split(".", 2)
            state.setdefault(int(idx), {})[key] = value
    for name, value in meta["scalars"].items():
        idx, key = name.split(".", 1)
        state.setdefault(int(idx), {})[key] = value
    groups = [{k: (tuple(v) if k == "betas" else v) for k, v in g.items()} for g in meta["param_groups"]]
    current = opt.state_dict()["param_groups"]
    if [len(g["params"]) for g in groups] != [len(g["params"]) for g in current]:
        raise CheckpointError("the checkpoint's optimizer holds a different set of trainable parameters "
                              f"({[len(g['params']) for g in groups]} vs {[len(g['params']) for g in current]} "
                              "per group); was train.freeze changed?")
    opt.load_state_dict({"state": state, "param_groups": groups})


# ---------------------------------------------------------------------- save / load --------
def save_checkpoint(folder: Path, policy, optimizer: torch.optim.Optimizer, state: TrainerState,
                    rng_per_rank: list[dict[str, Any]], ema=None, adapter: dict | None = None,
                    keep: int = 3) -> Path:
    """Write ``folder/step_<N>`` atomically, point ``last`` at it, and keep the newest ``keep``."""
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / f"step_{state.step}"
    tmp = folder / f".tmp_step_{state.step}_{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    policy.save_pretrained(tmp / "policy")
    if adapter is not None:
        (tmp / "policy" / "observation_adapter.json").write_text(json.dumps(adapter, indent=2, sort_keys=True))
    tensors, opt_meta = _optimizer_to_flat(optimizer)
    rng_json = []
    for rank, rng in enumerate(rng_per_rank):
        tensors.update({f"rng.{rank}.{k}": v.contiguous().cpu() for k, v in rng["tensors"].items()})
        rng_json.append(rng["json"])
    if ema is not None:
        tensors.update({k: v.contiguous().cpu() for k, v in ema.state_dict().items()})
    save_file(tensors, str(tmp / STATE_TENSORS))
    meta = {"format": FORMAT_VERSION, "step": state.step, "epoch": state.epoch,
            "batch_in_epoch": state.batch_in_epoch, "world_size": state.world_size,
            "ema_updates": ema.updates if ema is not None else 0, "optimizer": opt_meta, "rng": rng_json,
            "extra": state.extra}
    (tmp / STATE_JSON).write_text(json.dumps(meta))
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    pointer = folder / ".last.tmp"
    pointer.write_text(final.name + "\n")
    pointer.replace(folder / "last")
    steps = sorted((p for p in folder.glob("step_*") if p.is_dir() and p.name[5:].isdigit()),
                   key=lambda p: int(p.name[5:]))
    for old in steps[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def latest_checkpoint(folder: Path) -> Path | None:
    """The folder ``last`` points at, or None when there is no complete checkpoint."""
    pointer = folder / "last"
    if not pointer.is_file():
        return None
    target = folder / pointer.read_text().strip()
    if not (target / STATE_JSON).is_file():
        raise CheckpointError(f"{pointer} points at {target.name}, which is not a complete checkpoint; "
                              f"delete {pointer} to fall back to starting over")
    return target


def read_checkpoint(path: Path) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """(JSON metadata, tensors) of a step folder, with clear errors for missing/corrupt files."""
    for name in (STATE_JSON, STATE_TENSORS, "policy/config.json", "policy/model.safetensors"):
        if not (path / name).is_file():
            raise CheckpointError(f"checkpoint {path} has no {name}; it is incomplete or not a trainer checkpoint")
    try:
        meta = json.loads((path / STATE_JSON).read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path / STATE_JSON} is not valid JSON ({e})") from e
    if meta.get("format") != FORMAT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format {meta.get('format')!r}, this version reads {FORMAT_VERSION}")
    return meta, load_file(str(path / STATE_TENSORS))


def restore_optimizer(optimizer: torch.optim.Optimizer, meta: dict[str, Any], tensors: dict[str, Tensor]) -> None:
    _optimizer_from_flat(optimizer, tensors, meta["optimizer"])


def rank_rng(meta: dict[str, Any], tensors: dict[str, Tensor], rank: int) -> dict[str, Any] | None:
    """The saved RNG state of ``rank``, or None if the checkpoint came from a smaller world."""
    if rank >= len(meta["rng"]):
        return None
    prefix = f"rng.{rank}."
    return {"tensors": {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)},
            "json": meta["rng"][rank]}
