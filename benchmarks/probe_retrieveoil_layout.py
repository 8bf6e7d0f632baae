"""RetrieveOil: do the frozen features show which drawer holds each bottle while the drawers are open?

RetrieveOil's memory class (the drawer of the *named* bottle) depends on the instruction, so the
generic cue probe (``probe_cue_legibility.py``) cannot read it off a frame. This probe asks the
frame-level question instead: at the first frames of each demonstration (all drawers open, every
bottle in view), predict the drawer of each bottle type from the cached features, with the
grouped-CV ridge classifier of the cue probe (held-out demonstrations, feature noise as there).

    python benchmarks/probe_retrieveoil_layout.py DATA/RetrieveOil-lite.hdf5 --encoder patch4 \
        --json benchmarks/results/retrieveoil_layout_probe.json
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

import h5py
import numpy as np

from prism.evaluation.report import write_json

_spec = importlib.util.spec_from_file_location("probe_cue_legibility", Path(__file__).with_name("probe_cue_legibility.py"))
cue = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cue)

BOTTLES = ("olive oil", "vinegar", "soy sauce")
FRAMES = (0, 8, 16)  # drawers still open: the expert starts closing them after these


def layout_probe(dataset: Path, encoder_id: str, noise: float = cue.FEATURE_NOISE) -> dict:
    from prism.data.features import open_feature_cache

    cache = open_feature_cache(dataset, encoder_id, rebuild=True, log=None)  # built or refreshed as needed
    feats, labels, groups = {c: [] for c in cache.cameras}, [], []
    with h5py.File(dataset, "r") as f:
        demos = sorted(f["data"].keys(), key=lambda k: int(k.split("_")[1]))
        for gi, d in enumerate(demos):
            meta = json.loads(f["data"][d].attrs["ep_meta"])
            if meta.get("task") != "RetrieveOil":
                raise ValueError(f"{dataset}: demo {d} is a {meta.get('task')} demonstration, not RetrieveOil")
            where = {b: int(k) for k, b in meta["params"]["layout"].items() if b is not None}
            for c in cache.cameras:
                feats[c].append(cache.features(d, c, list(FRAMES)).astype(np.float32).reshape(len(FRAMES), -1))
            labels += [[where.get(b, -1) for b in BOTTLES]] * len(FRAMES)
            groups += [gi] * len(FRAMES)
    labels, groups = np.array(labels), np.array(groups)
    x_cam = {c: np.concatenate(v) for c, v in feats.items()}
    views = [[c] for c in cache.cameras] + [list(cache.cameras)]
    rows = {}
    for view in views:
        x = np.concatenate([x_cam[c] for c in view], 1)
        x = x + np.random.default_rng(0).normal(0.0, noise, x.shape)
        per_bottle = {}
        for j, b in enumerate(BOTTLES):
            m = labels[:, j] >= 0
            per_bottle[b] = cue.ridge_probe_accuracy(x[m], labels[m, j], groups[m])
        rows["+".join(view)] = per_bottle
    return {"probe": "retrieveoil_layout", "dataset": str(dataset), "encoder_id": encoder_id, "demos": len(demos),
            "frames": list(FRAMES), "feature_noise": noise, "chance": 1 / 3, "accuracy": rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path)
    p.add_argument("--encoder", default="patch4")
    p.add_argument("--json", type=Path, default=Path("benchmarks/results/retrieveoil_layout_probe.json"))
    args = p.parse_args()
    r = layout_probe(args.dataset, args.encoder)
    for view, accs in r["accuracy"].items():
        print(f"{view:<48s} " + "  ".join(f"{b}: {a:.2f}" for b, a in accs.items()) + f"  (chance {r['chance']:.2f})")
    write_json(args.json, r)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
