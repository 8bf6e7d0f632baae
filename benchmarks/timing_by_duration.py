"""Timing outcomes by the stated duration: how a policy's evaluated trials on a cook task went.

`prism eval` records each trial's seed and milestones; this script rebuilds each trial's scene
from its seed (no rendering) to read the duration its instruction stated, and counts, per
duration, how the timed event went: early, on time, late, never (the burner was on and never
turned off / the vegetable never added) or never on. A policy that ignores the stated duration
shows one timing for every duration (e.g. on time for 4 s, early for 5.5 s and 7 s).

    CookMeat               the burner's switch-off, by ``duration_s``
    CookMeatAndVegetable   the vegetable's addition, by ``add_delay_s`` (the first timer)

    python benchmarks/timing_by_duration.py RUN/eval/eval.json [more eval.json ...] --json out.json
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

from prism.evaluation.report import write_json

EVENTS = {"CookMeat": ("duration_s", "off", "burner_off"), "CookMeatAndVegetable": ("add_delay_s", "add", "veg_added")}


def outcome(milestones: dict, prefix: str, happened: str) -> str:
    for k in ("early", "on_time", "late"):
        if milestones.get(f"{prefix}_{k}"):
            return k
    if not milestones.get("burner_on"):
        return "never_on"
    return "never" if not milestones.get(happened) else "unclassified"


def breakdown(eval_json: Path, envs: dict) -> dict:
    from remembench.registry import make

    report = json.loads(eval_json.read_text())
    out = {}
    for task, res in report["tasks"].items():
        if task not in EVENTS:
            continue
        param, prefix, happened = EVENTS[task]
        env = envs.setdefault((task, res["variant"]), make(task, res["variant"], render=False))
        counts: dict[str, Counter] = {}
        for trial in res["per_trial"]:
            if "milestones" not in trial:
                raise SystemExit(f"{eval_json}: its trials carry no milestones (written before prism eval recorded "
                                 "them); evaluate the checkpoint again")
            env.reset(seed=trial["seed"])
            stated = f"{env.sim_env.spec.params[param]:g}s"
            counts.setdefault(stated, Counter())[outcome(trial["milestones"], prefix, happened)] += 1
        out[task] = {"checkpoint": report.get("checkpoint"), "success": res["success"], "successes": res["successes"],
                     "trials": res["trials"], "event": f"{prefix} ({param})",
                     "by_stated": {k: dict(v) for k, v in sorted(counts.items(), key=lambda kv: float(kv[0][:-1]))}}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("evals", type=Path, nargs="+", help="eval.json files written by prism eval / prism experiment")
    p.add_argument("--json", type=Path, help="also write the breakdowns here")
    args = p.parse_args()
    envs: dict = {}
    rows = []
    for path in args.evals:
        for task, r in breakdown(path, envs).items():
            rows.append({"eval": str(path), "task": task, **r})
            parts = ", ".join(f"{k}: " + " ".join(f"{o} {n}" for o, n in sorted(v.items())) for k, v in r["by_stated"].items())
            print(f"{path}  {task} {r['successes']}/{r['trials']}  {r['event']} by stated time -> {parts}")
    if args.json:
        write_json(args.json, rows)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
