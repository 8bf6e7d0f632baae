"""``remembench`` command line: one sub-command per job. Run ``remembench <command> --help`` for details."""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help). A module provides add_arguments(parser) and run(args) -> int.
COMMANDS = {
    "list": ("remembench.listing", "list the tasks, their memory variables and horizons"),
    "render": ("remembench.render", "PNG of both cameras, or MP4 of the expert's episode"),
    "certify": ("remembench.certify", "memory certificate: expert, memoryless expert, chance, decision-obs probe"),
    "collect": ("remembench.collect", "collect expert demonstrations into a robomimic-layout HDF5 file"),
    "teleop": ("remembench.teleop", "drive a task with robosuite's keyboard or SpaceMouse device"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="remembench",
        description="ReMemBench: memory-dependent kitchen manipulation tasks on robosuite, headless on a CPU.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name and (e.name == module or module.startswith(e.name + ".")):
                continue  # command not part of this install (e.g. collect.py not written yet)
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
    try:
        return int(args._run(args) or 0)
    except ValueError as e:  # bad input: a clear message, not a traceback
        print(f"remembench {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
