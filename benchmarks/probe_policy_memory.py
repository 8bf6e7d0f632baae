"""What does a trained policy hold at the decision? A linear probe of what its action head reads.

The cue probe (``probe_cue_legibility.py``) asks whether the frozen features show the memory
variable while it is in view. This probe asks the next question of a trained checkpoint: run
held-out demonstrations through the policy, teacher-forced (the demo's own observations at the
policy's memory stride, on the control steps where closed-loop evaluation calls it: 0, s, 2s, ...),
and read the per-step representation the action head reads. Is the memory class (the task's
``memory_class_now``: the saucer, the spot, the drawer of the named bottle) linearly decodable
from it

- while the cue is in view (``cue``): the policy sees it at all;
- after the cue's last sight and before the decision (``carry``): it is kept;
- at the calls whose actions execute a decision step, before the expert commits (``decision``): it
  is there when it is needed?

A memory checkpoint that fails its rollouts with decision-step accuracy near chance does not
carry (or bind) the cue; one near 1 carries it and fails downstream, in the head or the
manipulation. A no-memory checkpoint (n = 1) is the control: its decision-step accuracy must sit
at chance, as the memory certificate promises for the observations. Labels come from replaying
each demonstration (``probe_cue_legibility.replay_labels``; no rendering; kept in a cache file beside
the demonstrations for the next run); the classifier is the
cue probe's grouped k-fold ridge (held-out demos score, inner folds pick the ridge), balanced
accuracy against chance 1/K.

    python benchmarks/probe_policy_memory.py DATA/RetrieveOil-lite-perturb0.15.hdf5 --first-demo 50 \\
        --checkpoints RUN_A/policy RUN_B/policy --json benchmarks/results/policy_memory_probe.json

``--first-demo`` skips the demonstrations the checkpoints were trained on (collection is seeded, so
a larger collection with the same seed starts with the training demos).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import math
import time
from pathlib import Path

import h5py
import numpy as np
import torch

from prism.evaluation.report import write_json

_spec = importlib.util.spec_from_file_location("probe_cue_legibility", Path(__file__).with_name("probe_cue_legibility.py"))
cue = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cue)

PHASES = ("cue", "carry", "decision")
CARRY_BIN = 32  # control steps per point of the carry curve (1.6 s at 20 Hz)


def demo_keys(dataset: Path, first_demo: int, max_demos: int | None) -> list[str]:
    with h5py.File(dataset, "r") as f:
        keys = sorted(f["data"].keys(), key=lambda k: int(k.split("_")[1]))
    keys = [k for k in keys if int(k.split("_")[1]) >= first_demo][:max_demos]
    if len(keys) < 10:
        raise SystemExit(f"{dataset}: only {len(keys)} demonstrations at or after --first-demo {first_demo}; the "
                         "grouped 5-fold probe needs at least 10 held-out demos (collect more with the same seed)")
    return keys


LABEL_FIELDS = ("cue_window", "decision_step", "memory_class")


def label_cache_key(dataset: Path) -> str:
    """What the replayed labels depend on: the demonstration file (size and modification time) and
    ReMemBench's code (the tasks and experts that replay it). Any change starts a fresh cache."""
    import remembench

    digest = hashlib.sha256()
    st = dataset.stat()
    digest.update(f"{st.st_size}:{st.st_mtime_ns}".encode())
    for py in sorted(Path(remembench.__file__).parent.rglob("*.py")):
        digest.update(py.read_bytes())
    return digest.hexdigest()


def replayed_labels(dataset: Path, demos: list[str], cache: Path | None) -> tuple[dict, int]:
    """``probe_cue_legibility.replay_labels`` of each demo and the task's number of memory classes,
    read from ``cache`` (an .npz) where an earlier run replayed them for the same file and code; the
    demos replayed now are added to it. Replaying takes minutes for 80 demos, reading it a second."""
    key = label_cache_key(dataset) if cache is not None else None
    stored: dict[str, dict[str, np.ndarray]] = {}
    k = None
    if cache is not None and cache.exists():
        try:
            with np.load(cache, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    k = int(z["num_choices"])
                    for name in z.files:
                        demo, _, field = name.partition("/")
                        if field in LABEL_FIELDS:
                            stored.setdefault(demo, {})[field] = z[name]
        except (OSError, ValueError, KeyError) as e:  # unreadable or from an older layout: replay again
            print(f"label cache {cache} not used ({e}); replaying", flush=True)
            stored, k = {}, None
    missing = [d for d in demos if set(stored.get(d, {})) != set(LABEL_FIELDS)]
    if missing:
        import remembench

        with h5py.File(dataset, "r") as f:
            meta0 = json.loads(f["data"][missing[0]].attrs["ep_meta"])
            env = remembench.make(meta0["task"], meta0["variant"], render=False,
                                  horizon=max(f["data"][d]["actions"].shape[0] for d in missing) + 1)
            k = env.unwrapped.sim_env.num_choices
            for d in missing:
                stored[d] = cue.replay_labels(env, f["data"][d])
            env.close()
        if cache is not None:
            arrays = {f"{d}/{field}": lab[field] for d, lab in stored.items() for field in LABEL_FIELDS}
            tmp = cache.with_name(cache.name + ".tmp.npz")  # written whole, then renamed: never half a cache
            try:
                np.savez(tmp, key=np.array(key), num_choices=np.array(k), **arrays)
                tmp.replace(cache)
            except OSError as e:  # a read-only dataset folder: the probe goes on, only the cache is lost
                tmp.unlink(missing_ok=True)
                print(f"label cache {cache} not written ({e}); the probe goes on without it. Give "
                      "--label-cache PATH in a writable folder to keep the replayed labels", flush=True)
    return {d: stored[d] for d in demos}, k


def default_label_cache(dataset: Path) -> Path:
    return dataset.with_name(dataset.name + ".probe_labels.npz")


def phase_labels(dataset: Path, demos: list[str], cache: Path | None = None
                 ) -> tuple[dict[str, dict[str, np.ndarray]], int, dict]:
    """Per demo, per control step: the phase (``PHASES`` index, -1 = none), the control steps since
    the cue's last sight (carry steps; -1 elsewhere) and the memory class. ``cache``: see
    ``replayed_labels`` (None: replay every demo)."""
    out = {}
    with h5py.File(dataset, "r") as f:
        meta0 = json.loads(f["data"][demos[0]].attrs["ep_meta"])
    replayed, k = replayed_labels(dataset, demos, cache)
    for d in demos:
        lab = replayed[d]
        phase = np.full(len(lab["memory_class"]), -1)
        since = np.full(len(phase), -1)  # carry steps: control steps since the cue's last sight
        decision = np.flatnonzero(lab["decision_step"])
        seen = np.flatnonzero(lab["cue_window"])
        # the cue before the decision only: after it, the task may show the answer again (an opened drawer)
        phase[seen[seen < decision[0]] if len(decision) else seen] = 0
        if len(decision) and len(seen) and seen[0] < decision[0]:
            last_sight = seen[seen < decision[0]].max()
            phase[last_sight + 1:decision[0]] = 1
            since[last_sight + 1:decision[0]] = np.arange(1, decision[0] - last_sight)
        phase[decision] = 2
        phase[lab["memory_class"] < 0] = -1
        out[d] = {"phase": phase, "since": since, "memory_class": lab["memory_class"]}
    return out, k, meta0


Steps = np.ndarray  # control steps of a demo's policy calls
Features = np.ndarray  # (calls, d_model): the representation the action head reads at each call


READS = ("representation", "actions")


def head_inputs(checkpoint: Path, dataset: Path, demos: list[str],
                read: str = "representation") -> tuple[dict[str, tuple[Steps, Features]], dict]:
    """Per demo: (control steps of its memory steps 0, s, 2s, ..., what is probed there): the
    representation the head reads, or (``read="actions"``) the s actions the head predicts for
    execution (normalised, flattened): does the plan follow the memory, not only the features?"""
    if read not in READS:
        raise ValueError(f"read must be one of {READS}, got {read!r}")
    from prism.evaluate import Checkpoint

    ck = Checkpoint.load(checkpoint)
    policy = ck.policy.eval()
    s = ck.memory_stride
    with h5py.File(dataset, "r") as f:
        longest = max(f["data"][d]["actions"].shape[0] for d in demos)
    # one window spans a whole demo: the banded attention mask keeps each step to the policy's own n
    # memory steps, so this equals streaming (PrismPolicy's docstring), and it is one forward per demo
    window = math.ceil(longest / s) + 1
    ds = ck.history_dataset(dataset, window, demos=demos)
    out = {}
    for i in range(len(ds)):
        d, t = ds.window(i)
        if t % s:  # closed loop calls the policy on steps 0, s, 2s, ...: the phase-0 window only
            continue
        item = ds[i]
        batch = {k: (v[None] if isinstance(v, torch.Tensor) else v) for k, v in item.items()}
        with torch.no_grad():
            feats, step_pad = policy._encode_batch(batch)
            if read == "actions":  # the first s actions of each step's chunk: what closed loop executes
                feats = policy.head(feats)[0][:, :, :s].flatten(2)
        real = ~step_pad[0]
        out[d] = (ds.memory_steps_of(t)[real.numpy()], feats[0][real].float().numpy())
    ds.close()
    missing = sorted(set(demos) - set(out))
    if missing:
        raise RuntimeError(f"{checkpoint}: no phase-0 window for {missing[:3]}...")
    info = {"checkpoint": str(checkpoint), "policy": policy.name, "memory_steps": policy.config.memory_steps,
            "memory_stride": s, "read": read}
    return out, info


def call_phases(phase: np.ndarray, steps: np.ndarray, stride: int) -> np.ndarray:
    """The phase of each policy call at control steps ``steps``: a call whose executed actions (its
    step and the stride - 1 after it) include a decision step is a decision call, even when the
    decision window is shorter than the stride and falls between calls; otherwise its own step's phase."""
    out = phase[steps].copy()
    for j, t in enumerate(steps):
        if (phase[t:t + stride] == 2).any():
            out[j] = 2
    return out


def _score(samples: list[tuple[np.ndarray, int, int]]) -> dict:
    row = {"samples": len(samples), "demos": len({g for _, _, g in samples})}
    if row["demos"] >= 5:  # the grouped 5-fold split needs a demo per fold
        row["accuracy"] = cue.ridge_probe_accuracy(np.stack([x for x, _, _ in samples]),
                                                   np.array([y for _, y, _ in samples]),
                                                   np.array([g for _, _, g in samples]))
    return row


def probe_checkpoint(checkpoint: Path, dataset: Path, demos: list[str], labels: dict, every: int = 1,
                     carry_bin: int = CARRY_BIN, read: str = "representation") -> dict:
    reps, info = head_inputs(checkpoint, dataset, demos, read)
    by_phase = {p: [] for p in range(len(PHASES))}
    by_since: dict[int, list] = {}
    for gi, d in enumerate(demos):
        steps, feats = reps[d]
        lab = labels[d]
        phase = call_phases(lab["phase"], steps, info["memory_stride"])
        for p in by_phase:
            for j in np.flatnonzero(phase == p)[::every]:
                sample = (feats[j], int(lab["memory_class"][steps[j]]), gi)
                by_phase[p].append(sample)
                if p == 1:
                    by_since.setdefault((int(lab["since"][steps[j]]) - 1) // carry_bin, []).append(sample)
    curve = [{"since_from": b * carry_bin + 1, "since_to": (b + 1) * carry_bin, **_score(by_since[b])}
             for b in sorted(by_since)]
    return {**info, "phases": {name: _score(by_phase[p]) for p, name in enumerate(PHASES)},
            "carry_by_time": [c for c in curve if "accuracy" in c]}


def plot(results: list[dict], chance: float, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in results:
        xs = [0.0] + [(c["since_from"] + c["since_to"]) / 2 for c in r["carry_by_time"]]
        ys = [r["phases"]["cue"].get("accuracy", np.nan)] + [c["accuracy"] for c in r["carry_by_time"]]
        line, = ax.plot(xs, ys, marker="o", label=r.get("label") or f"{r['policy']} n={r['memory_steps']}")
        dec = r["phases"]["decision"].get("accuracy")
        if dec is not None:
            ax.scatter([max(xs) + 40], [dec], marker="*", s=140, color=line.get_color(), zorder=3)
    ax.axhline(chance, color="grey", ls="--", lw=1, label="chance")
    ax.set_xlabel("control steps since the cue was last in view (0: in view; star: at the decision)")
    ax.set_ylabel("balanced accuracy of the memory class")
    ax.set_ylim(0, 1.05)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, help="demonstrations with a feature cache for the checkpoints' encoder")
    p.add_argument("--checkpoints", type=Path, nargs="+", required=True, help="policy (or run) folders")
    p.add_argument("--labels", nargs="+", default=None, help="one name per checkpoint for the table and the plot")
    p.add_argument("--first-demo", type=int, default=0, help="skip demos with a lower index (the training demos)")
    p.add_argument("--max-demos", type=int, default=None)
    p.add_argument("--every", type=int, default=1, help="probe every Nth labelled memory step of a phase")
    p.add_argument("--carry-bin", type=int, default=CARRY_BIN, help="control steps per point of the carry curve")
    p.add_argument("--read", choices=READS, default="representation",
                   help="probe the representation the action head reads (default) or the actions it predicts "
                        "for execution (the first stride-many of each chunk)")
    p.add_argument("--label-cache", type=Path, default=None,
                   help="where the replayed labels are kept between runs (default: DATASET.probe_labels.npz "
                        "beside the demonstrations; rebuilt when the file or ReMemBench's code changes)")
    p.add_argument("--no-label-cache", action="store_true", help="replay every demo and keep nothing")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=Path("benchmarks/results/policy_memory_probe.json"),
                   help="results; the plot is written next to it (.png)")
    args = p.parse_args()
    if args.labels is not None and len(args.labels) != len(args.checkpoints):
        p.error(f"--labels gives {len(args.labels)} names for {len(args.checkpoints)} checkpoints")
    torch.set_num_threads(args.threads)
    demos = demo_keys(args.dataset, args.first_demo, args.max_demos)
    t0 = time.perf_counter()
    cache = None if args.no_label_cache else (args.label_cache or default_label_cache(args.dataset))
    labels, k, meta = phase_labels(args.dataset, demos, cache)
    print(f"{meta['task']}: {len(demos)} held-out demos labelled in {time.perf_counter() - t0:.0f} s "
          f"(chance {1 / k:.2f})", flush=True)
    results = []
    for i, ck in enumerate(args.checkpoints):
        r = probe_checkpoint(ck, args.dataset, demos, labels, args.every, args.carry_bin, args.read)
        r["label"] = args.labels[i] if args.labels else f"{r['policy']} n={r['memory_steps']}"
        results.append(r)
        cells = "  ".join(f"{ph} {row.get('accuracy', float('nan')):.2f} "
                          f"({row['samples']} samples / {row['demos']} demos)" for ph, row in r["phases"].items())
        print(f"{r['label']:<24s} {cells}", flush=True)
        print(" " * 25 + "carry: " + "  ".join(f"{c['since_from']}-{c['since_to']}: {c['accuracy']:.2f}"
                                               for c in r["carry_by_time"]), flush=True)
    write_json(args.json, {"probe": "policy_memory", "dataset": str(args.dataset), "task": meta["task"],
                           "variant": meta["variant"], "first_demo": args.first_demo, "demos": len(demos),
                           "num_choices": k, "chance": 1.0 / k, "every": args.every, "carry_bin": args.carry_bin,
                           "read": args.read,
                           "results": results})
    png = args.json.with_suffix(".png")
    what = "" if args.read == "representation" else " (read off the predicted actions)"
    plot(results, 1.0 / k, png, f"{meta['task']}-{meta['variant']}: demonstrations {demos[0]} to {demos[-1]}{what}")
    print(f"wrote {args.json} and {png}")


if __name__ == "__main__":
    main()
