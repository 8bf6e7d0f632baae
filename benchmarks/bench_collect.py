"""Demonstration-collection throughput: episodes per minute for each lite task with W workers.

Times the real ``remembench collect`` path end to end (worker start-up, env construction,
expert rollouts with rendering, part files, the final merge) into a temporary folder, so
the numbers are what a user waits for. Two measurements:

  * throughput: ``--episodes`` demos of every task (default: all registered lite tasks);
  * the target: ``--check-task TASK`` collects ``--check-episodes`` (50) demos and reports
    whether it took under ``--check-minutes`` (20) on ``--workers`` (2) processes.

    python benchmarks/bench_collect.py --out results/collect.json
    python benchmarks/bench_collect.py --check-task CookMeat --out results/collect_50.json
    python benchmarks/bench_collect.py --quick --out /tmp/collect.json   # seconds: checks the script works

Timings need a quiet machine: do not run other jobs meanwhile; the JSON records the load
average before and after each run and the CPU count.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from prism.data.hdf5 import DemoFile
from prism.evaluation.report import write_json
from remembench.collect import collect


def measure(task: str, episodes: int, args: argparse.Namespace, workdir: Path) -> dict:
    out = workdir / f"{task}-{args.variant}-{episodes}.hdf5"
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    collect(task, episodes, out, workers=args.workers, seed=args.seed, variant=args.variant,
            camera_size=args.camera_size, render=not args.no_render, progress=not args.no_progress,
            env_factory=args.env_factory, expert_factory=args.expert_factory)
    wall = time.perf_counter() - t0
    with DemoFile(out) as f:
        steps = sum(f.num_samples(d) for d in f.demo_keys)
        failed_seeds = sum(int(f.ep_meta(d).get("attempt", 0)) for d in f.demo_keys)
        assert len(f.demo_keys) == episodes, f"{out}: {len(f.demo_keys)} demos, expected {episodes}"
    result = {
        "task": task, "variant": args.variant, "episodes": episodes, "workers": args.workers,
        "camera_size": args.camera_size, "render": not args.no_render,
        "wall_s": round(wall, 2), "episodes_per_min": round(episodes / wall * 60.0, 2),
        "control_steps": steps, "steps_per_s": round(steps / wall, 1),
        "mean_episode_steps": round(steps / episodes, 1), "failed_seeds_skipped": failed_seeds,
        "file_mb": round(out.stat().st_size / 1e6, 2),
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
    }
    if not args.keep:
        out.unlink()
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="*", default=None, help="tasks to time (default: every registered task)")
    p.add_argument("--episodes", type=int, default=10, help="demos per task for the throughput table")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", default="lite", choices=("lite", "full"))
    p.add_argument("--camera-size", type=int, default=128)
    p.add_argument("--no-render", action="store_true")
    p.add_argument("--check-task", default=None, help="also time the 50-demo target on this task")
    p.add_argument("--check-episodes", type=int, default=50)
    p.add_argument("--check-minutes", type=float, default=20.0)
    p.add_argument("--skip-throughput", action="store_true", help="only run --check-task")
    p.add_argument("--quick", action="store_true",
                   help="2 demos of the fake test env (tests/_collect_helpers.py): checks the script runs")
    p.add_argument("--env-factory", default=None, help=argparse.SUPPRESS)
    p.add_argument("--expert-factory", default=None, help=argparse.SUPPRESS)
    p.add_argument("--workdir", type=Path, default=None, help="where the files go (default: a temp dir)")
    p.add_argument("--keep", action="store_true", help="keep the collected files")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--out", type=Path, default=None, help="JSON results file (default: print only)")
    args = p.parse_args(argv)

    if args.quick:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        args.env_factory = "_collect_helpers:make_fake_env"
        args.expert_factory = "_collect_helpers:make_fake_expert"
        args.tasks, args.episodes, args.camera_size = ["Fake"], 2, 16
        if args.check_task:
            args.check_task, args.check_episodes = "Fake", 4
    if args.tasks is None:
        import remembench

        args.tasks = list(remembench.available_tasks())
        if not args.tasks:
            print("no ReMemBench tasks are registered", file=sys.stderr)
            return 1

    report = {"benchmark": "collect", "python": platform.python_version(), "machine": platform.machine(),
              "cpu_count": os.cpu_count(), "quick": args.quick, "throughput": [], "target": None}
    with tempfile.TemporaryDirectory(prefix="bench_collect_") as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        if not args.skip_throughput:
            for task in args.tasks:
                row = measure(task, args.episodes, args, workdir)
                report["throughput"].append(row)
                print(f"{task:>28s}: {row['episodes_per_min']:7.2f} episodes/min "
                      f"({row['steps_per_s']:.0f} steps/s, {row['wall_s']:.1f} s)", flush=True)
        if args.check_task:
            row = measure(args.check_task, args.check_episodes, args, workdir)
            row["target_minutes"] = args.check_minutes
            row["passed"] = row["wall_s"] < args.check_minutes * 60.0
            report["target"] = row
            print(f"{args.check_episodes} demos of {args.check_task}: {row['wall_s'] / 60:.1f} min "
                  f"({'PASS' if row['passed'] else 'FAIL'}: target < {args.check_minutes:g} min)", flush=True)
    if args.out:
        write_json(args.out, report)
    else:
        print(json.dumps(report, indent=2))
    return 0 if report["target"] is None or report["target"]["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
