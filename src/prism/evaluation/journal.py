"""Finished trials of one evaluation, written down as they finish, so an interrupted evaluation resumes.

A JSON-lines file: a header naming the evaluation (the weights by sha256, task, seeds,
trial count, execution options), then one line per finished trial and one for the gate trace.
A rerun with the same header skips the trials already there; a journal of another evaluation is
set aside (``.stale``) and the evaluation starts over; a last line cut short by a kill is dropped
(its trial runs again). Trials whose environment crashed beyond its retries are run again too.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from .runner import TrialResult


def _as_json(x: Any) -> Any:
    """``x`` as it reads back from JSON (tuples as lists, other objects as strings): comparable to a header read back."""
    return json.loads(json.dumps(x, sort_keys=True, default=str))


def folder_fingerprint(folder: str | Path) -> str:
    """sha256 over the files of a policy folder: a policy retrained in place is another policy."""
    h = hashlib.sha256()
    for f in sorted(p for p in Path(folder).iterdir() if p.is_file()):
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


class TrialJournal:
    def __init__(self, path: str | Path, identity: dict):
        self.path = Path(path)
        self.identity = _as_json(identity)

    def load(self) -> tuple[dict[int, TrialResult], list[float]]:
        """(trials finished earlier by this same evaluation, by env seed; its gate trace, or [])."""
        trials: dict[int, TrialResult] = {}
        gate_trace: list[float] = []
        lines = self.path.read_text().splitlines() if self.path.exists() else []
        header = _parse(lines[0]) if lines else None
        if header is None or header.get("evaluation") != self.identity:
            if lines:
                stale = self.path.with_name(self.path.name + ".stale")
                self.path.replace(stale)
                print(f"[eval] {self.path} belongs to another evaluation (other checkpoints or settings); "
                      f"kept as {stale.name}, starting over")
            self._rewrite([])
            return trials, gate_trace
        kept = []
        for line in lines[1:]:
            record = _parse(line)
            if record is None:  # cut short by a kill: that trial runs again
                break
            if "trial" in record:
                try:
                    t = TrialResult(**record["trial"])
                except TypeError:  # written by another version of the evaluator: run it again
                    break
                if t.error is None:
                    trials[t.seed] = t
                    kept.append(record)
            elif "gate_trace" in record:
                gate_trace = list(record["gate_trace"])
                kept.append(record)
        if len(kept) != len(lines) - 1:
            self._rewrite(kept)  # appends must follow whole lines
        return trials, gate_trace

    def add_finished(self, trials: list[TrialResult], gate_trace: list[float] = ()) -> int:
        """Write down trials finished by an earlier evaluation of the same policy with the same settings
        (other evaluation seeds or trial counts: a trial depends only on its seed) as if this one had run
        them; trials already here are kept. Returns how many were added."""
        done, trace = self.load()
        added = [t for t in trials if t.error is None and t.seed not in done]
        for t in added:
            self.add_trial(t)
        if not trace and gate_trace:
            self.add_gate_trace(list(gate_trace))
        return len(added)

    def add_trial(self, trial: TrialResult) -> None:
        self._append({"trial": _as_json(asdict(trial))})

    def add_gate_trace(self, trace: list[float]) -> None:
        self._append({"gate_trace": [float(g) for g in trace]})

    def _append(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")

    def _rewrite(self, records: list[dict]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in [{"evaluation": self.identity}, *records]))
        tmp.replace(self.path)


def _parse(line: str) -> dict | None:
    try:
        record = json.loads(line)
    except json.JSONDecodeError:
        return None
    return record if isinstance(record, dict) else None
