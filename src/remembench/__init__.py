"""ReMemBench: memory-dependent manipulation tasks for visuomotor policies, headless on a CPU.

    import remembench, gymnasium as gym
    env = gym.make("remembench/CookMeat-lite-v0")        # or remembench.make("CookMeat", "lite")
    expert = remembench.make_expert(env)

This package never imports ``prism``.
"""

import logging
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must be set before mujoco loads a GL backend
# robosuite logs a dozen start-up warnings per env (missing private macros, unused controller
# parts of PandaOmron); keep its errors, drop the chatter. Set REMEMBENCH_ROBOSUITE_LOGS=1 to see it.
if not os.environ.get("REMEMBENCH_ROBOSUITE_LOGS"):
    logging.getLogger("robosuite_logs").addFilter(lambda record: record.levelno >= logging.ERROR)

from remembench.env import PROPRIO_KEYS  # noqa: E402
from remembench.kitchen.cameras import CAMERAS, IMAGE_KEYS  # noqa: E402
from remembench.registry import TASKS, VARIANTS, available_tasks, make, register_gym_envs  # noqa: E402


def make_expert(env, noise: float = 0.0, memoryless: bool = False, seed: int | None = None):
    """The scripted expert for ``env`` (gymnasium env of any wrapping depth); see remembench.experts."""
    from remembench.experts import make_expert as _make

    return _make(env, noise=noise, memoryless=memoryless, seed=seed)


register_gym_envs()

__all__ = ["make", "make_expert", "available_tasks", "PROPRIO_KEYS", "CAMERAS", "IMAGE_KEYS", "TASKS", "VARIANTS"]
