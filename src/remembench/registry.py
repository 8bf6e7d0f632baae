"""The one task registry: task name -> environment class, and gymnasium ids ``remembench/<Task>-<variant>-v0``."""

from __future__ import annotations

import importlib

# task name -> (module, class); modules load lazily so `remembench list` stays fast
TASKS = {
    "RetrieveFruit": ("remembench.tasks.spatial", "RetrieveFruit"),
    "RetrieveOil": ("remembench.tasks.spatial", "RetrieveOil"),
    "CookMeat": ("remembench.tasks.prospective", "CookMeat"),
    "CookMeatAndVegetable": ("remembench.tasks.prospective", "CookMeatAndVegetable"),
    "WashAndReturnToContainer": ("remembench.tasks.associative", "WashAndReturnToContainer"),
    "WashAndReturnToOriginalSpot": ("remembench.tasks.associative", "WashAndReturnToOriginalSpot"),
    "MicrowaveBreadsticks": ("remembench.tasks.object_set", "MicrowaveBreadsticks"),
    "RelocateBowls": ("remembench.tasks.object_set", "RelocateBowls"),
}
VARIANTS = ("lite", "full")
# built but not yet certified: make() builds them by name, but they are left out of available_tasks()
# (and so of `remembench list`, tests and `certify all`)
EXPERIMENTAL: set[str] = set()


def _implemented(name: str) -> bool:
    module, cls = TASKS[name]
    try:
        return hasattr(importlib.import_module(module), cls)
    except ModuleNotFoundError:
        return False


def available_tasks() -> list[str]:
    """Task names that this install provides (variants: 'lite', 'full')."""
    return [n for n in TASKS if _implemented(n) and n not in EXPERIMENTAL]


def task_class(name: str):
    if name not in TASKS or not _implemented(name):  # experimental tasks still build when named
        raise ValueError(f"unknown task {name!r}; available tasks: {', '.join(available_tasks())}")
    module, cls = TASKS[name]
    return getattr(importlib.import_module(module), cls)


def parse_env_id(env_id: str) -> tuple[str, str]:
    """'remembench/CookMeat-lite-v0' or 'CookMeat-lite' -> ('CookMeat', 'lite')."""
    s = env_id.split("/", 1)[-1]
    if s.endswith("-v0"):
        s = s[:-3]
    task, _, variant = s.rpartition("-")
    if not task or variant not in VARIANTS:
        raise ValueError(f"cannot parse env id {env_id!r}; expected 'remembench/<Task>-<lite|full>-v0' "
                         f"with Task in {available_tasks()}")
    return task, variant


def make(task: str, variant: str = "lite", **options):
    """Build one task env (gymnasium API). Options: camera_size=128, render=True, horizon=None."""
    from remembench.env import RememEnv

    if "-" in task or "/" in task:
        task, variant = parse_env_id(task)
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose one of {list(VARIANTS)}")
    task_class(task)  # clear error for unknown names before anything is built
    return RememEnv(task, variant, **options)


def register_gym_envs() -> None:
    import gymnasium as gym

    for name in TASKS:
        for variant in VARIANTS:
            env_id = f"remembench/{name}-{variant}-v0"
            if env_id not in gym.registry:
                gym.register(id=env_id, entry_point="remembench.env:RememEnv",
                             kwargs={"task": name, "variant": variant}, disable_env_checker=True,
                             order_enforce=False)
