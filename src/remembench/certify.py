"""Memory certificates: ``remembench certify TASK --episodes N --json PATH``.

A task is certified when
  * the expert succeeds on >= 95% of seeded episodes,
  * the memoryless expert (the same state machine, guessing its memory field at decision
    steps) succeeds within 0.1 of chance (1/K for K values of the memory variable); where the
    episodes are too few to resolve 0.1, within two binomial standard errors instead (the
    probe's threshold below uses the same margin), and
  * decision-step observations carry no information on the memory variable. Decision steps
    are probed up to the moment the expert acts on its memory (after that the observation shows
    the decision, not the memory). A leave-one-episode-out
    1-nearest-neighbour classifier on both cameras (downsampled) + proprio, trained on
    class-balanced decision-step samples, does no better than chance plus a binomial margin.
    Neighbours from the sample's own episode are excluded: where the memory class changes
    within an episode (elapsed-time buckets), the nearest frame of the same episode is simply
    the next sampled step, which shares its bucket whatever the frames show; the question is
    whether the observation tells the class in an episode the classifier has not seen.
    Paired episodes (same seed, different memory values) also report the mean pixel
    difference of their first decision-step frames.
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import numpy as np

from remembench.env import PROPRIO_KEYS
from remembench.kitchen.cameras import IMAGE_KEYS

EXPERT_TARGET = 0.95
MEMORYLESS_TOLERANCE = 0.10
PROBE_EVERY = 4  # sample every 4th decision step for the probe
# The probe sees observations with noise like the policies' training augmentation: proprio noise
# std 5e-3 (the paper's recipe) and pixel noise std 0.02 on the 4x-downsampled images. Contact creep
# and sub-pixel jitter of a resting arm (physics, not task information) drown in it; an arm or an
# object a few millimetres elsewhere does not.
PROPRIO_NOISE = 5e-3
PIXEL_NOISE = 0.02
PROBE_METHOD = "leave-one-episode-out 1-NN"


def chance_margin(chance: float, n: int) -> float:
    """0.1, or two binomial standard errors of a rate at ``chance`` over ``n`` trials if larger: how far from
    chance a measured rate may fall by sampling noise alone (the memoryless check and the probe's threshold)."""
    return float(max(MEMORYLESS_TOLERANCE, 2 * np.sqrt(chance * (1 - chance) / n)))


def memoryless_tolerance(chance: float, episodes: int) -> float:
    """How far the memoryless expert's success over ``episodes`` may fall from chance."""
    return chance_margin(chance, episodes)


def _features(images: dict, obs: dict, rng: np.random.Generator | None = None) -> np.ndarray:
    parts = []
    for key in IMAGE_KEYS:
        img = images[key].astype(np.float32) / 255.0
        h, w, _ = img.shape
        f = 4 if h % 4 == 0 and w % 4 == 0 else 1
        small = img.reshape(h // f, f, w // f, f, 3).mean(axis=(1, 3)).ravel()
        if rng is not None:
            small = small + rng.normal(0, PIXEL_NOISE, small.shape)
        parts.append(small)
    proprio = np.concatenate([np.ravel(obs[k]) for k in PROPRIO_KEYS]).astype(np.float64)
    if rng is not None:
        proprio = proprio + rng.normal(0, PROPRIO_NOISE, proprio.shape)
    parts.append(proprio)
    return np.concatenate(parts).astype(np.float32)


def loo_1nn_balanced_accuracy(x: np.ndarray, y: np.ndarray, rng: np.random.Generator,
                              groups: np.ndarray | None = None) -> float:
    """Leave-one-out 1-NN, ties broken at random, scored as mean per-class recall.

    With ``groups`` (an episode id per sample), a sample's neighbours come from other groups only
    (leave-one-group-out); a sample with no other group to compare against is guessed at random.
    """
    # squared distances through the Gram matrix: (N, N) memory, not (N, N, D) (long waits give thousands of samples)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y)
    sq = (x * x).sum(1)
    d = np.maximum(sq[:, None] + sq[None, :] - 2.0 * (x @ x.T), 0.0)
    if groups is None:
        np.fill_diagonal(d, np.inf)
    else:
        groups = np.asarray(groups)
        if groups.shape != y.shape:
            raise ValueError(f"groups must give one id per sample: {groups.shape} vs {y.shape}")
        d[groups[:, None] == groups[None, :]] = np.inf
    pred = np.empty(len(y), dtype=int)
    for i in range(len(y)):
        row = d[i]
        best = np.flatnonzero(row <= row.min() + 1e-9) if np.isfinite(row.min()) else np.flatnonzero(np.arange(len(y)) != i)
        pred[i] = y[rng.choice(best)]
    return float(np.mean([np.mean(pred[y == c] == c) for c in np.unique(y)]))


def decision_probe(task: str, variant: str, episodes: int, seed: int = 10_000, camera_size: int = 128) -> dict:
    """Collect class-balanced decision-step observations from expert episodes and probe them."""
    from remembench.registry import make
    from remembench.rollout import run_expert_episode

    env = make(task, variant, render=False, camera_size=camera_size)
    k = env.unwrapped.sim_env.num_choices
    samples: dict[tuple, list] = collections.defaultdict(list)  # (context, class) -> [(features, episode id)]

    def on_decision(e, obs, info):
        if info["memory_class"] is None:
            return
        state["n"] += 1
        if state["n"] % PROBE_EVERY != 1 and state["first"] is not None:
            return
        images = e.unwrapped.render_cameras()
        if state["first"] is None:
            state["first"] = images
        # a task with several decisions (two timers) reports (decision context, class): each context is
        # probed on its own, since contexts look different by design (vegetable in hand vs in the pan)
        mc = info["memory_class"]
        context, cls = (mc if isinstance(mc, tuple) else (0, mc))
        samples[(int(context), int(cls))].append((_features(images, obs, noise_rng), state["episode"]))

    noise_rng = np.random.default_rng(seed + 1)
    pixel_diffs = []
    pairs = max(1, episodes // k)
    for p in range(pairs):
        firsts = []
        for c in range(k):
            state = {"n": 0, "first": None, "episode": p * k + c}
            run_expert_episode(env, seed=seed + p, memory_class=c, on_decision=on_decision)
            if state["first"] is not None:
                firsts.append(state["first"])
        for a in range(len(firsts)):
            for b in range(a + 1, len(firsts)):
                pixel_diffs.append(float(np.mean([np.abs(firsts[a][key].astype(float) - firsts[b][key]).mean()
                                                  for key in IMAGE_KEYS])))
    env.close()
    rng = np.random.default_rng(seed)
    paired = float(np.mean(pixel_diffs)) if pixel_diffs else None
    contexts = sorted({ctx for ctx, _ in samples})
    results = {ctx: _probe_context({c: v for (x, c), v in samples.items() if x == ctx}, rng) for ctx in contexts}
    if not results:
        return {"informative": False, "accuracy": None, "threshold": None, "samples_per_class": {},
                "mean_paired_pixel_diff": paired, "note": "no decision steps reached"}
    if len(results) == 1:
        return {**results[contexts[0]], "mean_paired_pixel_diff": paired}
    return {"informative": any(r["informative"] for r in results.values()),
            "contexts": {str(c): r for c, r in results.items()}, "mean_paired_pixel_diff": paired}


def _probe_context(samples: dict, rng: np.random.Generator) -> dict:
    counts = {str(c): len(v) for c, v in sorted(samples.items())}
    present = [c for c in sorted(samples) if samples[c]]
    if len(present) < 2:
        return {"informative": False, "samples_per_class": counts, "accuracy": None, "threshold": None,
                "note": "fewer than two memory classes reached decision steps"}
    n = min(len(samples[c]) for c in present)
    xs, ys, groups = [], [], []
    for c in present:
        idx = rng.choice(len(samples[c]), size=n, replace=False)
        xs += [samples[c][i][0] for i in idx]
        groups += [samples[c][i][1] for i in idx]
        ys += [c] * n
    x, y = np.stack(xs), np.array(ys)
    acc = loo_1nn_balanced_accuracy(x, y, rng, groups=np.array(groups))
    chance = 1.0 / len(present)
    threshold = chance + chance_margin(chance, len(y))
    return {"informative": bool(acc > threshold), "accuracy": acc, "threshold": float(threshold),
            "samples_per_class": counts, "balanced_samples": int(len(y)), "episodes": int(len(set(groups))),
            "method": PROBE_METHOD}


def certify(task: str, variant: str = "lite", episodes: int = 50, seed: int = 0, probe_episodes: int | None = None,
            progress: bool = False) -> dict:
    from remembench.registry import make
    from remembench.rollout import run_expert_episode

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    t0 = time.perf_counter()
    env = make(task, variant, render=False)
    chance = float(env.unwrapped.sim_env.chance_level())
    results = {}
    for label, memoryless in (("expert", False), ("memoryless", True)):
        runs = [run_expert_episode(env, seed=seed + i, memoryless=memoryless) for i in range(episodes)]
        results[label] = runs
        if progress:
            print(f"{task}-{variant} {label}: {np.mean([r.success for r in runs]):.3f}", flush=True)
    env.close()
    probe = decision_probe(task, variant, probe_episodes or max(2 * env.unwrapped.sim_env.num_choices, min(episodes, 24)))
    expert = float(np.mean([r.success for r in results["expert"]]))
    memoryless = float(np.mean([r.success for r in results["memoryless"]]))
    tolerance = memoryless_tolerance(chance, episodes)
    cert = {
        "task": task, "variant": variant, "episodes": episodes,
        "expert_success": expert, "memoryless_success": memoryless, "chance": chance,
        "decision_obs_informative": probe["informative"],
        "memoryless_tolerance": tolerance,
        "passed": bool(expert >= EXPERT_TARGET and abs(memoryless - chance) <= tolerance and not probe["informative"]),
        "expert_mean_steps": float(np.mean([r.steps for r in results["expert"]])),
        "expert_mean_seconds": float(np.mean([r.seconds for r in results["expert"]])),
        "decision_probe": probe, "probe_method": PROBE_METHOD, "probe_episodes": probe_episodes, "seed": seed,
        "wall_seconds": time.perf_counter() - t0,
    }
    return cert


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", help="task name (see `remembench list`) or 'all'")
    parser.add_argument("--variant", default="lite", choices=["lite", "full"])
    parser.add_argument("--episodes", type=int, default=50, help="episodes for expert and memoryless expert each")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--probe-episodes", type=int, default=None, help="episodes for the decision-observation probe")
    parser.add_argument("--json", type=Path, default=None,
                        help="write the certificate(s) here (rewritten after every task, so an interrupted 'all' keeps "
                             "what it finished)")
    parser.add_argument("--resume", action="store_true",
                        help="with --json: keep the certificates already in the file that were made with the same "
                             "variant, episodes, seed and probe, and certify only the rest")


def _same_run(cert: dict, args) -> bool:
    return (cert.get("variant") == args.variant and cert.get("episodes") == args.episodes
            and cert.get("seed") == args.seed and cert.get("probe_episodes") == args.probe_episodes
            and cert.get("probe_method") == PROBE_METHOD)


def _load_finished(path: Path | None, args) -> dict[str, dict]:
    if path is None or not path.exists():
        return {}
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"--resume: {path} is not valid JSON ({e}); move it away or drop --resume") from None
    old = old if isinstance(old, list) else [old]
    return {c["task"]: c for c in old if isinstance(c, dict) and "task" in c and _same_run(c, args)}


def run(args) -> int:
    from remembench.registry import available_tasks

    tasks = available_tasks() if args.task == "all" else [args.task]
    finished = _load_finished(args.json, args) if args.resume else {}
    certs = []
    for task in tasks:
        if task in finished:
            cert = finished[task]
            print(f"{task}-{args.variant}: kept the finished certificate in {args.json}", flush=True)
        else:
            cert = certify(task, args.variant, args.episodes, args.seed, args.probe_episodes, progress=True)
        certs.append(cert)
        print(json.dumps({k: v for k, v in cert.items() if k != "decision_probe"}, indent=None), flush=True)
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(certs[0] if len(tasks) == 1 else certs, indent=2))
    return 0 if all(c["passed"] for c in certs) else 1
