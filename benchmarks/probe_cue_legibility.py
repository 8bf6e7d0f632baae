"""Can a policy see the cue? A linear probe of the frozen features in the cue window.

A memory task fails for one of two reasons: the policy cannot read the memory variable off the
observations while it is in view (perception), or it reads it and does not carry it to the
decision (memory). This probe separates the two for one task, one demonstration file and one
encoder's feature cache (what the policy is trained on):

1. Each demonstration is replayed from its recorded reset seed and actions (no rendering) to
   label every step with the task's ``cue_window`` / ``decision_step`` flags and memory class;
   the replayed simulator states must match the recorded ones, otherwise the probe stops.
2. A ridge classifier on the cached features (per camera and both), trained on some demos and
   scored on held-out ones (grouped k-fold), predicts the memory class at cue-window steps and
   at decision steps. Balanced accuracy vs chance (1/K).

Cue-window accuracy near 1 means the encoder shows the cue; decision-step accuracy near chance
is the memory certificate's promise, measured here on the policy's own features. The memory
class is the task's ``memory_class_now``: where it depends on the instruction as well (which
of three bottles is named, RetrieveOil), a frame alone cannot give it and the cue-window score
is bounded by the instruction's share.

    python benchmarks/probe_cue_legibility.py DATA/RetrieveFruit-lite.hdf5 --encoder patch4 \
        --json benchmarks/results/cue_legibility.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import h5py
import numpy as np
import torch

from prism.evaluation.report import write_json

# Gaussian noise added to every feature before probing, as the certificate adds pixel noise: a
# resting arm's sub-pixel jitter or a drawer closed a millimetre less is consistent across demos and
# a noise-free linear probe on standardised features reads it, but it is far below what the
# policies' brightness/contrast augmentation moves. In feature units: for the patch encoders these
# are pixels in [-0.5, 0.5], so 0.02 is the certificate's pixel noise.
FEATURE_NOISE = 0.02
STATE_TOLERANCE = 1e-6  # replayed vs recorded simulator state (max abs): the collection is deterministic


class ReplayError(RuntimeError):
    """A demonstration's replay left its recorded trajectory: its labels cannot be trusted."""


def replay_labels(env, demo: h5py.Group) -> dict[str, np.ndarray]:
    """Per-step ``cue_window``, ``decision_step`` (bool) and ``memory_class`` (int, -1 = none) of one demo.

    The scripted expert runs alongside the recorded actions, so that a decision step counts only
    until the expert commits to its memory (as in the certificate): afterwards the arm's motion
    shows the decision and the observation gives the answer away.
    """
    import remembench

    meta = json.loads(demo.attrs["ep_meta"])
    # demos collected with execution perturbations were stepped with their executed actions
    actions = demo["executed_actions"][()] if "executed_actions" in demo else demo["actions"][()]
    states = demo["states"][()]
    obs, info = env.reset(seed=int(meta["seed"]))
    expert = remembench.make_expert(env, noise=float(meta.get("expert_noise", 0.0)), seed=int(meta["seed"]))
    expert.reset(obs, info)
    cue, decision, cls = [], [], []
    for t in range(len(actions)):
        drift = float(np.max(np.abs(env.unwrapped.get_state() - states[t])))
        if drift > STATE_TOLERANCE:
            raise ReplayError(f"{demo.name}: replayed state differs from the recorded one by {drift:.2e} at step {t}; "
                              "was it collected with another version of the task?")
        cue.append(bool(info["cue_window"]))
        decision.append(bool(info["decision_step"]) and not expert.committed)
        expert.act(obs, info)  # advances the expert's state machine; the recorded action is what is applied
        # (with perturbations the expert's noise-free action may differ: only its state machine matters)
        c = info["memory_class"]
        cls.append(-1 if c is None else int(c[-1] if isinstance(c, (tuple, list)) else c))
        obs, _, _, _, info = env.step(actions[t])
    return {"cue_window": np.array(cue), "decision_step": np.array(decision), "memory_class": np.array(cls)}


RIDGES = (0.01, 0.1, 1.0, 10.0)  # relative to the mean squared norm of a training sample


def _fold_ids(groups: np.ndarray, folds: int) -> np.ndarray:
    uniq = np.unique(groups)
    fold_of = dict(zip(np.random.default_rng(0).permutation(uniq), np.arange(len(uniq)) % folds))
    return np.array([fold_of[g] for g in groups])


def _ridge_predict(xtr: np.ndarray, ytr: np.ndarray, xte: np.ndarray, n_classes: int, ridge: float) -> np.ndarray:
    """One-hot least squares in the dual (features may outnumber samples), standardised inputs."""
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-6
    xtr, xte = (xtr - mu) / sd, (xte - mu) / sd
    onehot = np.eye(n_classes)[ytr]
    gram = xtr @ xtr.T
    reg = max(ridge * np.trace(gram) / len(gram), 1e-6)  # a constant training set has a zero Gram matrix
    alpha = np.linalg.solve(gram + reg * np.eye(len(gram)), onehot - onehot.mean(0))
    return (xte @ (xtr.T @ alpha)).argmax(1)


def _balanced(pred: np.ndarray, y: np.ndarray, n_classes: int) -> float:
    return float(np.mean([np.mean(pred[y == c] == c) for c in range(n_classes) if (y == c).any()]))


def ridge_probe_accuracy(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5) -> float:
    """Grouped k-fold balanced accuracy of a ridge classifier whose ridge is picked by an inner
    grouped k-fold on the training demos only (held-out demos never choose their own model)."""
    classes = np.unique(y)
    if len(classes) < 2:
        return float("nan")
    y_idx = np.searchsorted(classes, y)
    x = np.asarray(x, dtype=np.float64)
    fold = _fold_ids(groups, folds)
    pred = np.full_like(y_idx, -1)
    for k in range(folds):
        test = fold == k
        if not test.any() or test.all():
            continue
        xtr, ytr, gtr = x[~test], y_idx[~test], groups[~test]
        best = 1.0  # too few training demos to choose: a middle ridge
        if len(np.unique(gtr)) >= 2:
            inner = _fold_ids(gtr, min(3, len(np.unique(gtr))))  # 3 inner folds: the ridge choice needs no more
            scores = []
            for ridge in RIDGES:
                p = np.full_like(ytr, -1)
                for j in np.unique(inner):
                    m = inner == j
                    p[m] = _ridge_predict(xtr[~m], ytr[~m], xtr[m], len(classes), ridge)
                scores.append(_balanced(p, ytr, len(classes)))
            best = RIDGES[int(np.argmax(scores))]
        pred[test] = _ridge_predict(xtr, ytr, x[test], len(classes), best)
    return _balanced(pred, y_idx, len(classes))


def probe(dataset: Path, encoder_id: str, every: int = 4, max_demos: int | None = None,
          noise: float = FEATURE_NOISE) -> dict:
    import remembench
    from prism.data.features import open_feature_cache

    cache = open_feature_cache(dataset, encoder_id, rebuild=True, log=None)  # built or refreshed as needed
    with h5py.File(dataset, "r") as f:
        demos = sorted(f["data"].keys(), key=lambda k: int(k.split("_")[1]))[:max_demos]
        meta0 = json.loads(f["data"][demos[0]].attrs["ep_meta"])
        env = remembench.make(meta0["task"], meta0["variant"], render=False,
                              horizon=max(f["data"][d]["actions"].shape[0] for d in demos) + 1)
        k = env.unwrapped.sim_env.num_choices
        samples = {"cue_window": [], "decision_step": []}
        gaps = []  # control steps from the cue's last sight to the first decision: the memory span needed
        t0 = time.perf_counter()
        for gi, d in enumerate(demos):
            labels = replay_labels(env, f["data"][d])
            cue_at, dec_at = np.flatnonzero(labels["cue_window"]), np.flatnonzero(labels["decision_step"])
            if len(cue_at) and len(dec_at) and dec_at[0] > cue_at[0]:
                gaps.append(int(dec_at[0] - cue_at[cue_at < dec_at[0]].max()))
            feats = {c: cache.features(d, c).astype(np.float32).reshape(len(labels["memory_class"]), -1)
                     for c in cache.cameras}
            for phase in samples:
                steps = np.flatnonzero(labels[phase] & (labels["memory_class"] >= 0))[::every]
                for t in steps:
                    samples[phase].append(({c: feats[c][t] for c in cache.cameras}, labels["memory_class"][t], gi))
        env.close()
    replay_s = time.perf_counter() - t0
    views = [[c] for c in cache.cameras] + [list(cache.cameras)]
    rows = {}
    for phase, rows_in in samples.items():
        rows[phase] = {"samples": len(rows_in), "demos": len({g for _, _, g in rows_in})}
        if not rows_in:
            continue
        y = np.array([c for _, c, _ in rows_in])
        groups = np.array([g for _, _, g in rows_in])
        for view in views:
            x = np.stack([np.concatenate([fe[c] for c in view]) for fe, _, _ in rows_in])
            x = x + np.random.default_rng(0).normal(0.0, noise, x.shape)
            rows[phase]["+".join(view)] = ridge_probe_accuracy(x, y, groups)
    return {"probe": "cue_legibility", "dataset": str(dataset), "task": meta0["task"], "variant": meta0["variant"],
            "encoder_id": encoder_id, "feature_noise": noise, "demos": len(demos), "num_choices": k, "chance": 1.0 / k,
            "every": every, "replay_seconds": round(replay_s, 1), "phases": rows,
            "cue_to_decision_steps": ({"min": int(np.min(gaps)), "median": float(np.median(gaps)),
                                       "max": int(np.max(gaps))} if gaps else None)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("datasets", type=Path, nargs="+", help="demonstration files with a feature cache for --encoder")
    p.add_argument("--encoder", default="patch4", help="encoder id of the feature cache (built if missing)")
    p.add_argument("--every", type=int, default=4, help="probe every Nth labelled step")
    p.add_argument("--noise", type=float, default=FEATURE_NOISE,
                   help="std of the Gaussian noise added to the features (feature units; patch encoders: pixels)")
    p.add_argument("--max-demos", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=Path("benchmarks/results/cue_legibility.json"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    results = []
    for ds in args.datasets:
        r = probe(ds, args.encoder, args.every, args.max_demos, args.noise)
        results.append(r)
        for phase, row in r["phases"].items():
            accs = " ".join(f"{v}={row[v]:.2f}" for v in row if v not in ("samples", "demos"))
            print(f"{r['task']:<28s} {phase:<13s} {row['samples']:5d} samples / {row['demos']:2d} demos  "
                  f"{accs or 'no labelled steps'}  (chance {r['chance']:.2f})", flush=True)
        print(f"{r['task']:<28s} control steps from the cue's last sight to the first decision: "
              f"{r['cue_to_decision_steps']}", flush=True)
    write_json(args.json, {"encoder_id": args.encoder, "results": results})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
