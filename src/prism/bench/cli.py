"""Benchmarks. ``prism bench efficiency --json out/efficiency.json [--quick] [--device cpu|cuda]``

Numbers are printed and saved as JSON with a PNG plot next to it. Time nothing while other
work shares the CPU: set --threads explicitly and keep the machine otherwise idle.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCHMARK", required=True)
    eff = sub.add_parser("efficiency", help="streaming / training / unit-block cost of memory architectures vs n",
                         description=__import__("prism.bench.efficiency", fromlist=["x"]).__doc__,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    eff.add_argument("--json", type=Path, required=True, help="where to write the results (a .png plot goes beside it)")
    eff.add_argument("--quick", action="store_true",
                     help="16 visual tokens per camera, n in {8, 64, 512}, fewer repeats: minutes on 2 CPU cores")
    eff.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    eff.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: stable timings)")
    eff.add_argument("--n", type=int, nargs="+", help="memory budgets to sweep (overrides the default grid)")
    eff.add_argument("--tokens-per-camera", type=int, help="visual tokens per camera (default: 198, the paper's)")
    eff.add_argument("--protocols", nargs="+", choices=["stream", "train", "unit-block"],
                     help="subset of protocols to run")
    eff.add_argument("--archs", nargs="+", help="architectures to sweep (default prism full hybrid; "
                     "'prism+ckpt' = prism with checkpoint_local=True)")
    eff.add_argument("--attention", choices=["sdpa", "math"], default="sdpa",
                     help="attention kernel for every architecture: fused SDPA (default; memory linear in "
                          "length) or 'math', materialising softmax(QK^T) (standard attention, quadratic memory)")
    eff.add_argument("--no-other-policies", action="store_true",
                     help="skip the n=max streaming record of every other registered policy")


def run(args: argparse.Namespace) -> int:
    from . import efficiency as eff

    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise SystemExit("--device cuda: no CUDA device is available here; use --device cpu")
    s = (eff.EfficiencySettings.quick_settings(args.device, args.threads) if args.quick
         else eff.EfficiencySettings(device=args.device, threads=args.threads))
    if args.n:
        s.memory_steps = tuple(sorted(args.n))
    if args.tokens_per_camera:
        s.tokens_per_camera = args.tokens_per_camera
    if args.protocols:
        s.protocols = tuple(args.protocols)
    if args.archs:
        s.archs = tuple(args.archs)
    if args.no_other_policies:
        s.other_policies = False
    s.attention = args.attention
    print(f"efficiency benchmark: n={list(s.memory_steps)} tokens/camera={s.tokens_per_camera} "
          f"device={args.device} threads={s.threads} attention={s.attention}")
    result = eff.run_efficiency(s)
    png = eff.write_result(result, args.json)
    print("summary (prism / full at n=%s):" % result["summary"].get("n"))
    for k, v in result["summary"].items():
        print(f"  {k}: {v}")
    print(f"wrote {args.json} and {png}")
    return 0
