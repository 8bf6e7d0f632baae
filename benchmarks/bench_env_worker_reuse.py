"""What keeping the last evaluation's environment workers saves the next evaluation.

Every evaluation runs its environments in worker processes; starting one costs robosuite's imports
and the kitchen's model compile. The evaluator keeps the last evaluation's workers alive in the
process, so the next evaluation of the same environment (another checkpoint, more seeds, the
validation seeds of a grid) borrows them. This times the same evaluation (the task's scripted
expert, so no policy is involved) with fresh workers and again with the kept ones, ``--repeats``
times each, and reports the seconds of each and the difference per worker.

    python benchmarks/bench_env_worker_reuse.py --out env_worker_reuse.json
    python benchmarks/bench_env_worker_reuse.py --task RetrieveFruit --num-envs 2 --trials 2

Run on a quiet machine; the JSON records the load average.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import prism.evaluation.runner as runner
from prism.evaluation.agents import ExpertAgent
from prism.evaluation.report import write_json
from prism.evaluation.runner import RolloutConfig, run_rollouts


def timed_evaluation(cfg: RolloutConfig, fresh: bool) -> dict:
    if fresh:
        runner.close_idle_env_workers()  # the next evaluation starts its own workers
    start = time.perf_counter()
    res = run_rollouts(ExpertAgent(), cfg, progress=False)
    seconds = time.perf_counter() - start
    return {"workers": "fresh" if fresh else "kept", "seconds": seconds, "successes": sum(t.success for t in res.trials),
            "steps": sum(t.steps for t in res.trials)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--task", default="CookMeat")
    ap.add_argument("--trials", type=int, default=1, help="trials per evaluation")
    ap.add_argument("--num-envs", type=int, default=1, help="environment workers per evaluation")
    ap.add_argument("--repeats", type=int, default=3, help="evaluations timed each way, alternating")
    ap.add_argument("--out", help="write the measurements as JSON here")
    args = ap.parse_args(argv)
    if min(args.trials, args.num_envs, args.repeats) < 1:
        ap.error("--trials, --num-envs and --repeats must be >= 1")
    cfg = RolloutConfig(task=args.task, trials=args.trials, seeds=(0,), num_envs=args.num_envs, video_trials=0)
    load = os.getloadavg()
    rows = []
    for _ in range(args.repeats):
        for fresh in (True, False):
            rows.append(timed_evaluation(cfg, fresh))
            print(f"{rows[-1]['workers']:>5} workers: {rows[-1]['seconds']:6.2f} s "
                  f"({rows[-1]['successes']}/{args.trials} successes, {rows[-1]['steps']} steps)", flush=True)
    runner.close_idle_env_workers()
    mean = {w: sum(r["seconds"] for r in rows if r["workers"] == w) / args.repeats for w in ("fresh", "kept")}
    result = {
        "what": "seconds of one evaluation (the scripted expert) with fresh env workers and with the last "
                "evaluation's kept workers",
        "task": args.task, "trials": args.trials, "num_envs": args.num_envs, "repeats": args.repeats,
        "mean_seconds": mean, "saved_seconds_per_worker": (mean["fresh"] - mean["kept"]) / args.num_envs,
        "rows": rows,
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "loadavg_start": load, "python": sys.version.split()[0]},
    }
    print(f"mean: fresh {mean['fresh']:.2f} s, kept {mean['kept']:.2f} s; "
          f"{result['saved_seconds_per_worker']:.2f} s saved per worker")
    if args.out:
        write_json(args.out, result)
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
