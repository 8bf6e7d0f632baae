"""What streaming each environment alone costs the evaluator, against one batch for all.

The evaluator runs each environment through its own streaming copy of the policy (a batch of one),
so that a trial does not depend on ``--num-envs``; ``prism eval --batched-inference`` runs them as
one batch. This times the policy side only (``PolicyAgent.act``, no simulation, no rendering) for
1..N environments both ways, after the memory has been filled as in a rollout, and reports the
seconds per call, per environment, and the ratio alone / batched.

    python benchmarks/bench_eval_inference.py --out bench_eval_inference.json --plot bench_eval_inference.png
    python benchmarks/bench_eval_inference.py --policy runs/prism/policy --device cuda   # a trained policy, a GPU
    python benchmarks/bench_eval_inference.py --envs 1 2 --fill 2 --calls 2            # smoke run

Without ``--policy`` it builds the lite recipe's PRISM (d=128, 3 layers, n=64 memory steps, chunk
16, patch4 features of two cameras, MiniLM-sized instructions) with random weights: the cost does
not depend on the weights. Run on a quiet machine; the JSON records the load average and threads.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import torch

import prism
from prism.bench.streaming import random_observation
from prism.evaluation.agents import PolicyAgent
from prism.evaluation.report import write_json

LITE_PRISM = dict(d_model=128, n_layers=3, n_heads=4, head_hidden=256, memory_steps=64, chunk_size=16,
                  state_dim=23, action_dim=11, text_dim=384, tokens_per_camera=4, feature_dim=48)


def build_policy(path: str | None, device: str) -> torch.nn.Module:
    policy = prism.load_policy(path) if path else prism.make_policy("prism", **LITE_PRISM)
    return policy.eval().to(device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_agent(policy, num_envs: int, batched: bool, fill: int, calls: int, repeats: int, seed: int = 0) -> dict:
    """Seconds per ``act`` call with ``num_envs`` live environments, after ``fill`` calls filled the memory."""
    device = next(policy.parameters()).device
    keys = list(random_observation(policy, 1))
    keys.remove("action")  # the agent feeds back the executed action itself
    gen = torch.Generator().manual_seed(seed)

    def observations():  # one observation per environment, each a batch of one as an env worker sends it
        return [{k: v[0] for k, v in random_observation(policy, 1, gen).items() if k in keys} for _ in range(num_envs)]

    agent = PolicyAgent(policy, lambda obs: {k: torch.stack([o[k] for o in obs]) for k in keys},
                        memory_stride=1, device=device, batched=batched)
    runs = []
    for _ in range(repeats):
        agent.reset(num_envs)
        for _ in range(fill):
            agent.act(observations(), [{}] * num_envs)
        timed = [observations() for _ in range(calls)]
        _sync(device)
        start = time.perf_counter()
        for obs in timed:
            agent.act(obs, [{}] * num_envs)
        _sync(device)
        runs.append((time.perf_counter() - start) / calls)
    best = min(runs)  # the least disturbed repeat
    return {"num_envs": num_envs, "batched": batched, "seconds_per_call": best,
            "seconds_per_env_step": best / num_envs, "repeats": [round(r, 6) for r in runs]}


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for batched, label in ((False, "each environment alone (default)"), (True, "one batch (--batched-inference)")):
        pts = [(r["num_envs"], 1e3 * r["seconds_per_call"]) for r in rows if r["batched"] == batched]
        ax.plot(*zip(*pts), marker="o", label=label)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("environments per wave (--num-envs)")
    ax.set_ylabel("policy time per call (ms)")
    ax.set_title("Evaluator inference cost, policy side only")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--policy", help="a trained policy folder (default: the lite recipe's PRISM, random weights)")
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 2, 4, 8, 16], help="numbers of environments to time")
    ap.add_argument("--fill", type=int, default=32,
                    help="calls before timing, to fill the memory (a lite episode is 28-40 memory steps)")
    ap.add_argument("--calls", type=int, default=20, help="timed calls per repeat")
    ap.add_argument("--repeats", type=int, default=3, help="repeats per cell; the fastest is reported")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (prism eval's default is 1)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", help="write the measurements as JSON here")
    ap.add_argument("--plot", help="write a PNG of time per call against environments")
    args = ap.parse_args(argv)
    if min(args.envs) < 1 or args.fill < 0 or args.calls < 1 or args.repeats < 1:
        ap.error("--envs, --calls and --repeats must be >= 1 and --fill >= 0")
    torch.set_num_threads(args.threads)
    policy = build_policy(args.policy, args.device)
    rows = []
    with torch.no_grad():
        time_agent(policy, 1, False, args.fill, args.calls, 1)  # warm-up (allocator, kernels), not reported
        for n in args.envs:
            alone = time_agent(policy, n, False, args.fill, args.calls, args.repeats)
            batched = time_agent(policy, n, True, args.fill, args.calls, args.repeats)
            rows += [alone, batched]
            print(f"{n:3d} envs: alone {1e3 * alone['seconds_per_call']:8.2f} ms/call, "
                  f"batched {1e3 * batched['seconds_per_call']:8.2f} ms/call, "
                  f"ratio {alone['seconds_per_call'] / batched['seconds_per_call']:.2f}", flush=True)
    result = {
        "what": "PolicyAgent.act seconds per call (policy side only), each environment alone vs one batch",
        "policy": args.policy or "prism, lite recipe sizes, random weights",
        "parameters": sum(p.numel() for p in policy.parameters()),
        "fill_calls": args.fill, "timed_calls": args.calls, "repeats": args.repeats,
        "threads": args.threads, "device": args.device,
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "loadavg_start": os.getloadavg(), "python": sys.version.split()[0],
                    "torch": torch.__version__},
        "rows": rows,
        "ratio_alone_over_batched": {str(alone["num_envs"]): alone["seconds_per_call"] / batched["seconds_per_call"]
                                     for alone, batched in zip(rows[::2], rows[1::2])},
    }
    if args.out:
        write_json(args.out, result)
        print(f"wrote {args.out}")
    if args.plot:
        plot(rows, args.plot)
    return result


if __name__ == "__main__":
    main()
