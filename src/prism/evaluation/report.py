"""Evaluation outputs: JSON, a markdown table with trial counts, MP4 rollouts, the gate trace plot."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterable

import numpy as np

from .runner import RolloutResult, eval_seed_of, trial_index_of


def category_table(results: Iterable[RolloutResult], categories: dict[str, str]) -> dict[str, dict]:
    """Per-category success pooled over the trials of its tasks."""
    out: dict[str, dict] = {}
    for r in results:
        cat = categories.get(r.task, "uncategorised")
        c = out.setdefault(cat, {"successes": 0, "trials": 0, "tasks": []})
        d = r.to_dict()
        c["successes"] += d["successes"]
        c["trials"] += d["trials"]
        c["tasks"].append(r.task)
    for c in out.values():
        c["success"] = c["successes"] / c["trials"] if c["trials"] else float("nan")
    return out


def markdown_table(rows: list[dict], categories: dict[str, dict] | None = None) -> str:
    """rows: {"policy", "task", "success", "successes", "trials"[, "reached_decision", "memory_failures"]}.

    "reached decision" counts trials that got to the task's memory-dependent choice: failures
    before it are manipulation failures, failures after it are wrong or unfinished choices.
    "failed in memory" counts failed trials that made that choice wrongly (the task's memory-error
    milestones: the wrong drawer, a timer early or late, ...)."""
    lines = ["| policy | task | success | reached decision | failed in memory | trials |", "|---|---|---|---|---|---|"]
    for r in rows:
        s = "n/a" if math.isnan(r["success"]) else f"{r['success']:.2f} ({r['successes']}/{r['trials']})"
        d = f"{r['reached_decision']}/{r['trials']}" if "reached_decision" in r else "n/a"
        failed = r["trials"] - r["successes"]
        m = f"{r['memory_failures']}/{failed}" if r.get("memory_failures") is not None else "n/a"
        lines.append(f"| {r.get('policy', '')} | {r['task']} | {s} | {d} | {m} | {r['trials']} |")
    if any(r.get("milestones") for r in rows):
        lines += ["", milestone_table(rows).rstrip("\n")]
    if categories:
        lines += ["", "| category | success | trials |", "|---|---|---|"]
        for cat, c in sorted(categories.items()):
            lines.append(f"| {cat} | {c['success']:.2f} ({c['successes']}/{c['trials']}) | {c['trials']} |")
    return "\n".join(lines) + "\n"


def milestone_table(rows: list[dict]) -> str:
    """Where trials stopped: each row's task milestones (in task order) with how many trials reached
    each ("..._wrong", "..._early", "..._late" flags are memory-dependent choices made wrongly)."""
    lines = ["| policy | task | trials reaching each milestone |", "|---|---|---|"]
    for r in rows:
        if r.get("milestones"):
            reached = ", ".join(f"{name} {k}/{r['trials']}" for name, k in r["milestones"].items())
            lines.append(f"| {r.get('policy', '')} | {r['task']} | {reached} |")
    return "\n".join(lines) + "\n"


def write_json(path: Path, data: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float) + "\n")
    tmp.replace(path)


def write_videos(result: RolloutResult, folder: Path, fps: int = 20) -> list[Path]:
    import imageio.v2 as imageio

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    outcome = {t.seed: "error" if t.error is not None else "success" if t.success else "failure"
               for t in result.trials}
    paths = []
    for seed, frames in result.videos.items():
        if not frames:
            continue
        # named by the trial (its evaluation seed, and index within it) and how it ended
        name = f"{result.task}-{result.variant}-{result.agent}-seed{eval_seed_of(seed)}-trial{trial_index_of(seed)}"
        p = folder / f"{name}-{outcome.get(seed, 'unfinished')}.mp4"
        imageio.mimsave(p, [np.asarray(f) for f in frames], fps=fps, macro_block_size=1)
        paths.append(p)
    return paths


def plot_gate_trace(traces: dict[str, list[float]], path: Path, memory_stride: int = 1, title: str = "") -> Path | None:
    """Mean post-attention gate value per memory step of an episode, one line per policy."""
    traces = {k: v for k, v in traces.items() if v}
    if not traces:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2))
    for name, trace in traces.items():
        ax.plot(np.arange(len(trace)) * memory_stride, trace, label=name)
    ax.set_xlabel("control step")
    ax.set_ylabel("mean gate g(x)")
    ax.set_title(title or "gate values over an episode")
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
