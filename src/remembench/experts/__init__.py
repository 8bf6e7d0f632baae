"""Scripted experts, one per task: ``make_expert(env, noise=0.0, memoryless=False, seed=None)``."""

from __future__ import annotations

import importlib

EXPERTS = {
    "RetrieveFruit": ("remembench.experts.retrieve", "RetrieveFruitExpert"),
    "RetrieveOil": ("remembench.experts.retrieve", "RetrieveOilExpert"),
    "CookMeat": ("remembench.experts.cook", "CookMeatExpert"),
    "CookMeatAndVegetable": ("remembench.experts.cook", "CookMeatAndVegetableExpert"),
    "WashAndReturnToContainer": ("remembench.experts.wash", "WashAndReturnToContainerExpert"),
    "WashAndReturnToOriginalSpot": ("remembench.experts.wash", "WashAndReturnToOriginalSpotExpert"),
    "MicrowaveBreadsticks": ("remembench.experts.object_set", "MicrowaveBreadsticksExpert"),
    "RelocateBowls": ("remembench.experts.object_set", "RelocateBowlsExpert"),
}


def make_expert(env, noise: float = 0.0, memoryless: bool = False, seed: int | None = None):
    base = env.unwrapped
    task = getattr(base, "task", None)
    if task not in EXPERTS:
        raise ValueError(f"no expert for env {env!r}; make_expert needs a ReMemBench env (tasks: {sorted(EXPERTS)})")
    module, cls = EXPERTS[task]
    return getattr(importlib.import_module(module), cls)(env, noise=noise, memoryless=memoryless, seed=seed)
