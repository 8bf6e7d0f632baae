"""The one registry of policies. Every architecture and ablation is a registered name.

A registration is (policy class, config class, default overrides). ``make_policy(name,
**overrides)`` builds the config (validated in ``__post_init__``) and the policy; an
override that the architecture's config does not have is rejected by name.
"""

from __future__ import annotations

import importlib
import json
import pkgutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import ConfigError, PolicyConfig, config_fields
from .base import Policy


@dataclass(frozen=True)
class PolicySpec:
    name: str
    policy_class: type[Policy]
    defaults: dict[str, Any] = field(default_factory=dict)
    description: str = ""

    @property
    def config_class(self) -> type[PolicyConfig]:
        return self.policy_class.config_class


_REGISTRY: dict[str, PolicySpec] = {}
_LOADED = False


def register_policy(name: str, policy_class: type[Policy], description: str = "", **defaults: Any) -> None:
    if name in _REGISTRY and _REGISTRY[name].policy_class is not policy_class:
        raise ValueError(f"policy name {name!r} is already registered")
    unknown = set(defaults) - config_fields(policy_class.config_class)
    if unknown:
        raise ConfigError(f"defaults {sorted(unknown)} are not fields of {policy_class.config_class.__name__}")
    _REGISTRY[name] = PolicySpec(name, policy_class, dict(defaults), description)


def _load_all() -> None:
    """Import every module of prism.policies once, so each registers its names."""
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    from .. import policies

    for mod in sorted(pkgutil.iter_modules(policies.__path__), key=lambda m: m.name):
        if mod.name not in ("base", "registry"):
            importlib.import_module(f"{policies.__name__}.{mod.name}")


def available_policies() -> list[str]:
    _load_all()
    return sorted(_REGISTRY)


def policy_spec(name: str) -> PolicySpec:
    _load_all()
    if name not in _REGISTRY:
        raise KeyError(f"unknown policy {name!r}; available: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def reads_object_coords(name: str) -> bool:
    """Whether the policy reads per-object pixel coordinates (observation.object_coords): its config
    has ``num_objects``, which the data then determines."""
    return "num_objects" in config_fields(policy_spec(name).config_class)


def make_config(name: str, **overrides: Any) -> PolicyConfig:
    spec = policy_spec(name)
    allowed = config_fields(spec.config_class)
    unknown = sorted(set(overrides) - allowed)
    if unknown:
        raise ConfigError(f"override(s) {unknown} do not apply to policy {name!r} "
                          f"({spec.config_class.__name__}); its fields are: {', '.join(sorted(allowed))}")
    return spec.config_class(**{**spec.defaults, **overrides})


def make_policy(name: str, **overrides: Any) -> Policy:
    """Build a registered policy; ``overrides`` are config fields (e.g. ``memory_steps=128``)."""
    config = make_config(name, **overrides)
    return policy_spec(name).policy_class(config, name=name)


def load_policy(path: str | Path, map_location: str = "cpu") -> Policy:
    """Load a folder written by ``Policy.save_pretrained`` (JSON config + safetensors; no pickle)."""
    path = Path(path)
    cfg_file, weights = path / "config.json", path / "model.safetensors"
    for f in (cfg_file, weights):
        if not f.exists():
            raise FileNotFoundError(f"{f} not found: a saved policy folder holds config.json and model.safetensors")
    try:
        meta = json.loads(cfg_file.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{cfg_file} is not valid JSON ({e}); the checkpoint is corrupt") from e
    spec = policy_spec(meta["policy"])
    config = spec.config_class.from_dict(meta["config"])
    policy = spec.policy_class(config, name=meta["policy"])
    policy.load_weights(weights)
    return policy.to(map_location)
