"""Trace one closed-loop trial of a trained policy: where the hand goes and what the fixtures do.

Where a policy fails, the success rate does not say why; this rolls one trial in-process (no
video, no worker processes) and prints, every ``--every`` control steps, the end-effector
position, the gripper opening, whether the step is a decision step, and every fixture state
(drawer openings, stove knobs, ...). The same trial seed as ``prism eval`` gives the same scene and,
on the same machine, the same rollout: the evaluator streams each environment alone, as this does
(checked on three quickstart trials: 322, 189 and 330 steps in both). Evaluations run with
``--batched-inference``, or before 2026-12-21, batched their environments' forward passes; their
trials can part from a trace (small numeric differences grow in a closed loop).

    python benchmarks/trace_rollout.py RUN/policy --task RetrieveOil --seed 1000000 --json trace.json

A policy trained with the privileged memory-label loss (``model.memory_label_weight``) also
reports, at every policy call, what its memory-label head reads off the representation the
action head gets: does the memory hold the cue closed loop, where the policy's own actions (not a
demonstration's) made the history? Several ``--seed`` values roll several trials and summarise
that readout at the decision (the calls made on decision steps) against where the policy went.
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
    from prism.evaluation.runner import plain_value

    ckpt = Checkpoint.load(policy_dir)
    ckpt.check_task(task)
    agent = PolicyAgent(ckpt.policy, ckpt.adapter, memory_stride=ckpt.memory_stride)
    readout_head = getattr(ckpt.policy, "memory_label_head", None)
    head_input: list = []
    hook = (ckpt.policy.head.register_forward_pre_hook(lambda _m, args: head_input.append(args[0].detach()))
            if readout_head is not None else None)
    env = remembench.make(task, variant, horizon=horizon, **ckpt.env_options())
    horizon = env.unwrapped.sim_env.task_horizon
    obs, info = env.reset(seed=seed)
    agent.reset(1)
    rows, calls, t, done = [], [], 0, False
    while not done:
        head_input.clear()
        chunk = agent.act([obs], [info])[0]
        if readout_head is not None and head_input:
            with torch.no_grad():
                probs = torch.softmax(readout_head(head_input[-1].reshape(-1, head_input[-1].shape[-1])[-1]), -1)
            calls.append({"step": t, "decision_step": bool(info.get("decision_step")),
                          "memory_readout": [round(float(p), 4) for p in probs]})
        for action in chunk:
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
    if hook is not None:
        hook.remove()
    out = {"task": task, "variant": variant, "seed": seed, "policy": policy_dir,
           "memory_value": plain_value(info["memory_value"]), "memory_class": plain_value(info.get("memory_class")),
           "success": bool(info["success"]), "steps": t,
           "milestones": {k: bool(v) for k, v in (info.get("milestones") or {}).items()}, "trace": rows}
    if readout_head is not None:
        out["calls"] = calls
    return out


def readout_summary(trials: list[dict]) -> dict:
    """The memory-label head's readout at the decision, closed loop: per trial the class it names
    (most probable, averaged over the calls made on decision steps) and whether that is the trial's
    class; over the trials, that accuracy and how it sits with where the policy went."""
    rows = []
    for tr in trials:
        at_decision = [c["memory_readout"] for c in tr.get("calls", []) if c["decision_step"]]
        named = int(np.argmax(np.mean(at_decision, 0))) if at_decision else None
        rows.append({"seed": tr["seed"], "memory_class": tr["memory_class"], "read_at_decision": named,
                     "decision_calls": len(at_decision), "success": tr["success"],
                     "milestones": tr["milestones"]})
    judged = [r for r in rows if r["read_at_decision"] is not None and r["memory_class"] is not None]
    right = [r for r in judged if r["read_at_decision"] == r["memory_class"]]
    return {"trials": len(rows), "reached_decision": len(judged),
            "readout_right_at_decision": len(right),
            "readout_accuracy_at_decision": len(right) / len(judged) if judged else None,
            "successes_when_read_right": sum(r["success"] for r in right),
            "successes_when_read_wrong": sum(r["success"] for r in judged if r not in right),
            "per_trial": rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policy", help="a trained policy folder (RUN/policy)")
    p.add_argument("--task", required=True)
    p.add_argument("--variant", default="lite", choices=["lite", "full"])
    p.add_argument("--seed", type=int, nargs="+", default=[1_000_000],
                   help="trial seed(s) (prism eval's first: 1000000; evaluation seed S gives S*10000 + 1000000 + i)")
    p.add_argument("--every", type=int, default=20, help="print every N control steps")
    p.add_argument("--horizon", type=int, help="stop after this many control steps (default: the task's)")
    p.add_argument("--json", help="also write the trace here")
    args = p.parse_args()
    torch.set_num_threads(1)
    trials = []
    for seed in args.seed:
        out = trace(args.policy, args.task, seed, args.variant, args.every, args.horizon)
        trials.append(out)
        print(f"{args.task}-{args.variant} seed {seed}: memory value {out['memory_value']}")
        if len(args.seed) == 1:
            for r in out["trace"]:
                fixtures = " ".join(f"{k}={v}" for k, v in r["fixtures"].items())
                print(f"{r['step']:4d} eef {r['eef']} gripper {r['gripper']:.3f} "
                      f"{'decision ' if r['decision_step'] else ''}{fixtures}")
        reached = [k for k, v in out["milestones"].items() if v]
        print(f"success {out['success']} after {out['steps']} steps; milestones: {', '.join(reached) or 'none'}")
    result: dict = trials[0] if len(trials) == 1 else {"trials": trials}
    if "calls" in trials[0]:
        summary = readout_summary(trials)
        result = {**result, "readout": summary}
        print(f"memory-label readout at the decision: right in {summary['readout_right_at_decision']} of "
              f"{summary['reached_decision']} trials that reached it; successes {summary['successes_when_read_right']} "
              f"when right, {summary['successes_when_read_wrong']} when wrong")
    if args.json:
        write_json(args.json, result)


if __name__ == "__main__":
    main()
