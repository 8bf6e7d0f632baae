"""Trace one closed-loop trial of a trained policy: where the hand goes and what the fixtures do.

Where a policy fails, the success rate does not say why; this rolls one trial in-process (no
video, no worker processes) and prints, every ``--every`` control steps, the end-effector
position, the gripper opening, whether the step is a decision step, and every fixture state
(drawer openings, stove knobs, ...). The same trial seed as ``prism eval`` gives the same trial.

    python benchmarks/trace_rollout.py RUN/policy --task RetrieveOil --seed 1000000 --json trace.json
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from prism.evaluation.report import write_json


def trace(policy_dir: str, task: str, seed: int, variant: str = "lite", every: int = 20,
          horizon: int | None = None) -> dict:
    """The trial as a dict: its memory value, success, steps and one row per ``every`` steps."""
    import remembench
    from prism.evaluate import Checkpoint
    from prism.evaluation.agents import PolicyAgent

    ckpt = Checkpoint.load(policy_dir)
    ckpt.check_task(task)
    agent = PolicyAgent(ckpt.policy, ckpt.adapter, memory_stride=ckpt.memory_stride)
    env = remembench.make(task, variant, horizon=horizon, **ckpt.env_options())
    horizon = env.unwrapped.sim_env.task_horizon
    obs, info = env.reset(seed=seed)
    agent.reset(1)
    rows, t, done = [], 0, False
    while not done:
        for action in agent.act([obs], [info])[0]:
            obs, _, term, trunc, info = env.step(action)
            t += 1
            done = bool(info["success"] or term or trunc or t >= horizon)
            if t % every == 0 or done:
                rows.append({"step": t, "eef": np.round(np.asarray(obs["robot0_eef_pos"], float), 3).tolist(),
                             "gripper": round(float(obs["robot0_gripper_qpos"][0]), 3),
                             "decision_step": bool(info["decision_step"]),
                             "fixtures": {k: np.round(np.asarray(v, float), 3).tolist()
                                              for k, v in info["privileged"]["fixtures"].items()}})
            if done:
                break
    env.close()
    return {"task": task, "variant": variant, "seed": seed, "policy": policy_dir,
            "memory_value": info["memory_value"], "success": bool(info["success"]), "steps": t, "trace": rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policy", help="a trained policy folder (RUN/policy)")
    p.add_argument("--task", required=True)
    p.add_argument("--variant", default="lite", choices=["lite", "full"])
    p.add_argument("--seed", type=int, default=1_000_000, help="trial seed (prism eval's first: 1000000)")
    p.add_argument("--every", type=int, default=20, help="print every N control steps")
    p.add_argument("--horizon", type=int, help="stop after this many control steps (default: the task's)")
    p.add_argument("--json", help="also write the trace here")
    args = p.parse_args()
    torch.set_num_threads(1)
    out = trace(args.policy, args.task, args.seed, args.variant, args.every, args.horizon)
    print(f"{args.task}-{args.variant} seed {args.seed}: memory value {out['memory_value']}")
    for r in out["trace"]:
        fixtures = " ".join(f"{k}={v}" for k, v in r["fixtures"].items())
        print(f"{r['step']:4d} eef {r['eef']} gripper {r['gripper']:.3f} "
              f"{'decision ' if r['decision_step'] else ''}{fixtures}")
    print(f"success {out['success']} after {out['steps']} steps")
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
