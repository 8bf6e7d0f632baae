"""ReMemBench speed on one core: control steps/s without rendering, policy observations/s with both cameras.

    python benchmarks/bench_env_speed.py --json results/env_speed.json [--tasks CookMeat ...] [--steps 300]

Targets (issue 3): >= 100 control steps/s without rendering, >= 40 observations/s with both cameras
at 128x128 (robosuite's default rendering of PandaOmron gives about 5-6/s). Also reports the mean
wall time of a lite expert episode (target < 10 s). Run it on a quiet machine: the load average it
ran under is recorded with the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from prism.evaluation.report import write_json  # noqa: E402


def pin_one_core() -> None:
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass


def measure(task: str, variant: str, steps: int, camera_size: int, episodes: int) -> dict:
    import remembench
    from remembench.rollout import run_expert_episode

    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, (steps, 11)).astype(np.float32)
    out = {"task": task, "variant": variant}

    env = remembench.make(task, variant, render=False)
    env.reset(seed=0)
    env.step(actions[0])  # first step compiles numba kernels
    t0 = time.perf_counter()
    for i, a in enumerate(actions):
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset(seed=i)
    out["control_steps_per_s_no_render"] = steps / (time.perf_counter() - t0)

    t0 = time.perf_counter()
    results = [run_expert_episode(env, seed=s) for s in range(episodes)]
    out["expert_episode_s"] = (time.perf_counter() - t0) / episodes
    out["expert_episode_steps"] = float(np.mean([r.steps for r in results]))
    out["expert_success"] = float(np.mean([r.success for r in results]))
    env.close()

    env = remembench.make(task, variant, render=True, camera_size=camera_size)
    env.reset(seed=0)
    env.step(actions[0])
    n = max(20, steps // 3)
    t0 = time.perf_counter()
    for i, a in enumerate(actions[:n]):
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset(seed=i)
    out["observations_per_s_two_cameras"] = n / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(n):
        env.unwrapped.render_cameras()
    out["camera_pairs_per_s_render_only"] = n / (time.perf_counter() - t0)
    out["camera_size"] = camera_size
    env.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="*", default=None, help="default: every available task")
    p.add_argument("--variant", default="lite", choices=["lite", "full"])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--episodes", type=int, default=3, help="expert episodes per task for the episode-time figure")
    p.add_argument("--camera-size", type=int, default=128)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--no-pin", action="store_true", help="do not pin the process to one core")
    args = p.parse_args(argv)
    if not args.no_pin:
        pin_one_core()
    import remembench

    tasks = args.tasks or remembench.available_tasks()
    load_before = os.getloadavg()
    rows = []
    for task in tasks:
        row = measure(task, args.variant, args.steps, args.camera_size, args.episodes)
        rows.append(row)
        print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    report = {
        "benchmark": "remembench_env_speed", "rows": rows,
        "targets": {"control_steps_per_s_no_render": 100, "observations_per_s_two_cameras": 40, "expert_episode_s": 10},
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
                    "pinned_one_core": not args.no_pin, "loadavg_before": load_before, "loadavg_after": os.getloadavg()},
    }
    if args.json:
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
