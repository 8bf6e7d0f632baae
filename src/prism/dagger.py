"""DAgger-style demonstrations: a trained policy drives, the scripted expert labels and finishes.

    prism dagger outputs/run/policy --task RetrieveFruit --episodes 20 --seed 1 --perturb 0.15 \\
        --out data/RetrieveFruit-dagger.hdf5
    prism train configs/lite_switches.yaml data.path=data/RetrieveFruit-expert.hdf5 \\
        'data.extra_paths=[data/RetrieveFruit-dagger.hdf5]'

Behaviour cloning learns the expert's actions on the expert's states; closed loop, the policy's own
errors lead it to states no demonstration shows (DAgger's argument). Here each episode starts under
the policy: it acts for the first K control steps (K drawn per episode in ``--handover LO HI`` x the
task horizon), the expert's plan running beside it all along and taking over at K. Every step's
recorded action is the expert's, so the file labels the states the policy itself reaches, and the
episode is kept only if it ends in success. With ``--replan`` the expert instead re-plans from the
scene at K (it skips what the policy already did and picks up what it holds: HG-DAgger's
intervention); its labels before K are then not meant as targets, so train with
``data.supervise_from_handover=true``. The output is an ordinary demonstration file
(``remembench collect`` with a driver: resumable, one part file per episode, the same layout), so
training reads it like any other, alone or beside expert demonstrations (``data.extra_paths``).

Use another ``--seed`` than the expert demonstrations' collection, so the scenes differ.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DRIVER = "prism.dagger:make_driver"


class PolicyDriver:
    """One streaming policy acting in one collection env, a control step at a time (remembench's driver
    protocol: ``reset(obs, info)``, ``act(obs, info) -> action``). It predicts a chunk every
    ``memory_stride`` steps, as in evaluation, and executes it step by step."""

    def __init__(self, checkpoint: str | Path, threads: int = 1, weights_sha256: str | None = None):
        import torch

        from .evaluate import Checkpoint, EvaluationError
        from .evaluation.agents import PolicyAgent

        torch.set_num_threads(int(threads))
        ckpt = Checkpoint.load(checkpoint)
        if weights_sha256 is not None and ckpt.fingerprint() != weights_sha256:
            raise EvaluationError(f"the policy in {ckpt.path} changed since this collection started (its weights "
                                  "differ): collect into another --out, or restore the policy")
        self.agent = PolicyAgent(ckpt.policy, ckpt.adapter, memory_stride=ckpt.memory_stride)
        self._queue: list = []

    def reset(self, obs: dict, info: dict) -> None:
        self.agent.reset(1)
        self._queue = []

    def act(self, obs: dict, info: dict):
        if not self._queue:
            self._queue = list(self.agent.act([obs], [info])[0])
        return self._queue.pop(0)


def make_driver(env: Any, driver_args: str) -> PolicyDriver:
    """remembench collect's driver factory: ``driver_args`` is the JSON that ``collect_dagger`` writes."""
    args = json.loads(driver_args)
    return PolicyDriver(args["checkpoint"], threads=args.get("threads", 1), weights_sha256=args.get("weights_sha256"))


def collect_dagger(checkpoint: str | Path, task: str, episodes: int, out: str | Path, *, variant: str = "lite",
                   seed: int = 1, handover: tuple[float, float] | None = None, perturb: float = 0.0,
                   camera_size: int | None = None, workers: int = 1, threads: int = 1,
                   allow_other_task: bool = False, replan: bool = False, **options: Any) -> Path:
    """Collect ``episodes`` successful policy-then-expert episodes of ``task`` with the policy at
    ``checkpoint`` (checked against the task and its observation layout before any episode runs).
    ``options`` go to :func:`remembench.collect.collect`. Returns ``out``."""
    from remembench.collect import collect

    from .evaluate import Checkpoint
    from .evaluation.runner import DEFAULT_CAMERA_SIZE

    ckpt = Checkpoint.load(checkpoint)
    ckpt.check_task(task, allow_other=allow_other_task)
    size = camera_size or ckpt.camera_size or DEFAULT_CAMERA_SIZE
    ckpt.check_layout(task, variant, size)
    driver_args = json.dumps({"checkpoint": str(ckpt.path.resolve()), "threads": int(threads),
                              "weights_sha256": ckpt.fingerprint()}, sort_keys=True)
    return collect(task, episodes, out, workers=workers, seed=seed, variant=variant, camera_size=size,
                   perturb=perturb, driver=DRIVER, driver_args=driver_args, handover=handover, replan=replan,
                   **ckpt.env_options(), **options)


def dagger_summary(path: str | Path) -> dict:
    """What a policy-then-expert file holds: episodes, the attempts the expert could not finish (its
    failed seeds), and how much of the kept episodes the policy drove (handover steps, step share)."""
    import h5py
    import numpy as np

    handovers, lengths, failed = [], [], 0
    with h5py.File(path, "r") as f:
        for name in f["data"]:
            meta = json.loads(f["data"][name].attrs["ep_meta"])
            if "handover_step" not in meta:
                raise ValueError(f"{path}: {name} was not collected with a driver (no handover_step in its ep_meta)")
            n = int(f["data"][name]["actions"].shape[0])
            handovers.append(min(int(meta["handover_step"]), n))
            lengths.append(n)
            failed += int(meta.get("attempt", 0))
    h = np.asarray(handovers)
    return {"episodes": len(lengths), "failed_attempts": failed,
            "policy_finished": int(sum(k >= n for k, n in zip(handovers, lengths))),
            "handover_median": float(np.median(h)), "handover_range": [int(h.min()), int(h.max())],
            "policy_step_share": float(h.sum() / max(1, sum(lengths))), "median_length": float(np.median(lengths))}


def add_arguments(p: argparse.ArgumentParser) -> None:
    from remembench.collect import DEFAULT_HANDOVER

    p.add_argument("checkpoint", help="policy folder (or run folder) written by `prism train`")
    p.add_argument("--task", required=True, help="ReMemBench task the policy was trained on")
    p.add_argument("--episodes", "-n", type=int, required=True, help="number of successful episodes to keep")
    p.add_argument("--out", "-o", type=Path, required=True, help="output HDF5 file")
    p.add_argument("--seed", "-s", type=int, default=1,
                   help="collection seed (default 1: not the expert demonstrations' usual 0, so scenes differ)")
    p.add_argument("--variant", default="lite", choices=("lite", "full"))
    p.add_argument("--handover", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="the expert takes over at a step drawn uniformly in [LO, HI] x the task horizon "
                        f"(default {DEFAULT_HANDOVER[0]} {DEFAULT_HANDOVER[1]})")
    p.add_argument("--replan", action="store_true",
                   help="the expert re-plans from the scene at the handover (skips what the policy did) instead "
                        "of continuing the plan that ran beside it; train on the file with "
                        "data.supervise_from_handover=true")
    p.add_argument("--perturb", type=float, default=0.0,
                   help="DART-style execution noise while the expert acts (as `remembench collect --perturb`)")
    p.add_argument("--camera-size", type=int, default=None,
                   help="camera image side (default: the policy's training demonstrations')")
    p.add_argument("--workers", "-w", type=int, default=1, help="collection processes, each with its own policy")
    p.add_argument("--threads", type=int, default=1, help="torch threads per process (default 1)")
    p.add_argument("--max-attempts", type=int, default=20, help="seeds tried per episode before giving up")
    p.add_argument("--allow-other-task", action="store_true", help="drive a task the policy was not trained on")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from remembench.collect import CollectionError

    from .evaluate import EvaluationError

    try:
        out = collect_dagger(args.checkpoint, args.task, args.episodes, args.out, variant=args.variant,
                             seed=args.seed, handover=tuple(args.handover) if args.handover else None,
                             perturb=args.perturb, camera_size=args.camera_size, workers=args.workers,
                             threads=args.threads, allow_other_task=args.allow_other_task, replan=args.replan,
                             max_attempts=args.max_attempts, progress=not args.quiet)
    except (CollectionError, EvaluationError, FileNotFoundError, ValueError) as e:
        print(f"prism dagger: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("prism dagger: interrupted; finished episodes are kept, rerun the same command to resume",
              file=sys.stderr)
        return 130
    s = dagger_summary(out)
    print(f"{s['episodes']} policy-then-expert episodes of {args.task}-{args.variant} in {out}: the policy drove "
          f"{100 * s['policy_step_share']:.0f} % of their steps (handover median {s['handover_median']:.0f}, range "
          f"{s['handover_range'][0]}-{s['handover_range'][1]}; {s['policy_finished']} finished by the policy alone), "
          f"{s['failed_attempts']} attempts discarded because the episode did not end in success")
    if args.replan:
        print("the expert re-planned at each handover: train on this file with data.supervise_from_handover=true")
    return 0
