"""``prism`` command line: one sub-command per job. Run ``prism <command> --help`` for details."""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help). A module provides add_arguments(parser) and run(args) -> int.
COMMANDS = {
    "quickstart": ("prism.quickstart", "collect demos, train PRISM and PRISM-no-memory, evaluate both"),
    "train": ("prism.train", "train a policy from a config file"),
    "eval": ("prism.evaluate", "closed-loop evaluation of a checkpoint in ReMemBench"),
    "dagger": ("prism.dagger", "DAgger-style demos: a trained policy drives, the scripted expert labels and finishes"),
    "compare": ("prism.evaluation.compare", "evaluations side by side: success with 95%% intervals, paired differences"),
    "experiment": ("prism.experiment", "grid of tasks x policies x seeds; memory-scaling study"),
    "bench": ("prism.bench.cli", "benchmarks (efficiency of memory architectures)"),
    "pretrain-encoder": ("prism.encoders.mae", "masked-autoencoder pretraining of the ViT encoder"),
    "cache-features": ("prism.data.features", "encode every frame of a dataset once with a frozen encoder"),
    "policies": ("prism.policies.listing", "list the registered policies with their parameter counts"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="prism",
        description="PRISM: visuomotor policies with short-term memory. Train, evaluate and benchmark "
                    "memory architectures on your demonstrations or on ReMemBench.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name and (e.name == module or module.startswith(e.name + ".") or e.name.startswith("prism")):
                continue  # command not part of this install
            raise
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    if hasattr(sys.stdout, "reconfigure"):  # a log file gets each line as it is printed, beside stderr's bars
        sys.stdout.reconfigure(line_buffering=True)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
