"""``remembench list``: the tasks with their category, memory variable and horizons."""

from __future__ import annotations


def add_arguments(parser) -> None:
    parser.add_argument("--ids", action="store_true", help="print gymnasium ids only")


def run(args) -> int:
    from remembench.registry import VARIANTS, available_tasks, task_class

    for name in available_tasks():
        cls = task_class(name)
        if args.ids:
            for v in VARIANTS:
                print(f"remembench/{name}-{v}-v0")
            continue
        horizons = ", ".join(f"{v} {cls.HORIZONS[v]}" for v in VARIANTS if v in cls.HORIZONS)
        print(f"{name:30s} {cls.CATEGORY:20s} memory: {cls.MEMORY_VARIABLE:24s} horizon: {horizons}")
        print(f"{'':30s} {cls.DESCRIPTION}")
    return 0
