"""List every registered policy with its parameter count at the default size."""

from __future__ import annotations

import argparse

from .registry import available_policies, make_policy, policy_spec


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-params", action="store_true", help="skip building each policy to count parameters")


def run(args: argparse.Namespace) -> int:
    for name in available_policies():
        spec = policy_spec(name)
        params = "" if args.no_params else f"{make_policy(name).num_parameters():>10,d}  "
        print(f"{name:<24s}{params}{spec.description}")
    return 0
