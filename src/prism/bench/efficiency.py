"""Efficiency of memory architectures as the memory budget n grows.

Three protocols, for ``prism``, ``full`` and ``hybrid`` at each n:

stream      seconds per new step of ``select_action`` with n steps already in memory, and the
            bytes of the streaming state (KV cache). The cache is prefilled to n steps by
            replicating a real step's keys/values (same sizes and cost as n real steps, in a
            fraction of the time), then real steps are timed.
train       forward + backward of the whole policy on one window of n steps (batch 1):
            seconds per iteration and peak memory.
unit-block  the paper's protocol: the smallest repeating unit of the backbone (flat: one
            block; PRISM: one local block + resampler + one global block + one fusion block)
            run forward + backward ``unit_repeats`` times on random tokens; seconds and peak
            memory are also reported per learnable parameter of that unit.

Every other registered policy gets a ``stream`` record at the largest n, so the cost of every
architecture is in one file. Peak memory: ``torch.cuda.max_memory_allocated`` on GPU, the
process's peak RSS above the level before the work on CPU.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ..policies import available_policies, make_policy
from ..policies.prism import PrismPolicy
from ..nn.attention import TokenMeta, attention_impl
from .memory import PeakMemory
from .streaming import random_observation, streaming_cost

CORE = ("prism", "full", "hybrid")
# benchmark-only variants: a registered policy with overrides
VARIANTS = {"prism+ckpt": ("prism", {"checkpoint_local": True})}


def build(arch: str, **overrides):
    name, extra = VARIANTS.get(arch, (arch, {}))
    return make_policy(name, **extra, **overrides)
PAPER_TOKENS_PER_CAMERA = 198   # 1 proprio + 2 x 198 visual + 1 action = 398 tokens per step


@dataclass
class EfficiencySettings:
    memory_steps: tuple[int, ...] = (4, 8, 16, 64, 128, 256, 512)
    tokens_per_camera: int = PAPER_TOKENS_PER_CAMERA
    stream_tokens_per_camera: int | None = None  # None: same as tokens_per_camera
    max_mask_bytes: float = 4e9  # skip (and record) dense-mask runs that would need more
    archs: tuple[str, ...] = CORE
    protocols: tuple[str, ...] = ("stream", "train", "unit-block")
    stream_steps: int = 10
    train_repeats: int = 2
    unit_repeats: int = 20
    other_policies: bool = True
    device: str = "cpu"
    threads: int = 1
    quick: bool = False
    attention: str = "sdpa"  # "math": every Attention materialises its scores (see nn.attention.attention_impl)

    @classmethod
    def quick_settings(cls, device: str = "cpu", threads: int = 1) -> "EfficiencySettings":
        # fewer visual tokens and a subset of n so a 2-core CPU finishes in minutes; n=512 stays
        # streaming stays at the paper's 398 tokens per step: it is cheap enough on a CPU
        return cls(memory_steps=(8, 64, 512), tokens_per_camera=16, stream_tokens_per_camera=PAPER_TOKENS_PER_CAMERA,
                   stream_steps=5, train_repeats=1, unit_repeats=3, device=device, threads=threads, quick=True)


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def prefill_stream(policy: PrismPolicy, n_steps: int, device) -> None:
    """Reset and fill the KV cache as if ``n_steps - 1`` steps had run; the next call is step n."""
    policy.reset(1)
    policy.select_action(random_observation(policy))
    state = policy._memory.stack
    reps = n_steps - 1
    if reps <= 1:
        return
    lp = int(state.caches[0].meta.is_prefix[0].sum())
    c = state.caches[0].num_tokens - lp
    temporal = policy.temporal
    for cache in state.caches:
        k_step, v_step = cache.k[:, :, lp:], cache.v[:, :, lp:]
        cache.k = torch.cat([cache.k[:, :, :lp], k_step.repeat(1, 1, reps, 1)], dim=2)
        cache.v = torch.cat([cache.v[:, :, :lp], v_step.repeat(1, 1, reps, 1)], dim=2)
        idx = torch.arange(reps * c, device=device)
        steps = TokenMeta(order=(lp + idx)[None], step=(idx // c)[None], is_global=(idx % c == c - 1)[None],
                          is_pad=torch.zeros(1, reps * c, dtype=torch.bool, device=device),
                          is_prefix=torch.zeros(1, reps * c, dtype=torch.bool, device=device))
        cache.meta = cache.meta.select(cache.meta.is_prefix[0]).cat(steps)
        cache.trim(reps, temporal.memory_steps, temporal.window_steps)
    state.next_order = lp + reps * c
    policy._t = reps


def measure_stream(policy, n: int, steps: int, device) -> dict:
    """Seconds per new step with n steps in memory, and the bytes of the streaming state."""
    if not isinstance(policy, PrismPolicy):  # recurrent / segment state: fill it with real steps
        r = streaming_cost(policy, n - 1, timed_steps=steps)
        return {"seconds": r["seconds_per_step"], "kv_bytes": r["state_bytes"], "peak_bytes": None}
    obs = random_observation(policy)
    prefill_stream(policy, n, device)
    policy.select_action(obs)  # warm-up step (its cache entry expires like any other)
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        policy.select_action(obs)
    _sync(device)
    return {"seconds": (time.perf_counter() - t0) / steps, "kv_bytes": policy.memory_bytes, "peak_bytes": None}


def _train_batch(cfg, n: int, device) -> dict:
    b = {"observation.state": torch.randn(1, n, cfg.state_dim, device=device),
         "task": torch.randn(1, cfg.text_dim, device=device),
         "action": torch.randn(1, n, cfg.chunk_size, cfg.action_dim, device=device)}
    for cam in cfg.cameras:
        b[f"observation.features.{cam}"] = torch.randn(1, n, cfg.tokens_per_camera, cfg.feature_dim, device=device)
    return b


def _timed_peak(fn, repeats: int, device) -> tuple[float, int]:
    """(seconds per call, peak bytes) of ``repeats`` calls after one warm-up call."""
    fn()  # warm-up (allocator, kernels)
    with PeakMemory(device) as pm:
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        _sync(device)
        seconds = (time.perf_counter() - t0) / repeats
    return seconds, pm.peak_bytes


def measure_train(policy, n: int, repeats: int, device) -> dict:
    policy.train()
    batch = _train_batch(policy.config, n, device)

    def step():
        policy.zero_grad(set_to_none=True)
        loss, _ = policy(batch)
        loss.backward()

    seconds, peak = _timed_peak(step, repeats, device)
    return {"seconds": seconds, "peak_bytes": peak, "kv_bytes": None}


def unit_policy(arch: str, tokens_per_camera: int, n: int):
    """The smallest repeating unit of each backbone."""
    layers = dict(n_layers=3, local_layers=1, fusion_layers=1) if arch.startswith("prism") else dict(n_layers=1)
    return build(arch, tokens_per_camera=tokens_per_camera, memory_steps=n, **layers)


def backbone_parameters(policy) -> int:
    shared = {id(p) for m in (policy.tokenizer, policy.head, policy.normalizer) for p in m.parameters()}
    return sum(p.numel() for p in policy.parameters() if id(p) not in shared and p.requires_grad)


def measure_unit_block(policy, n: int, repeats: int, device) -> dict:
    policy.train()
    cfg = policy.config
    tokens = torch.randn(1, n, cfg.tokens_per_step, cfg.d_model, device=device, requires_grad=True)
    timestep = torch.arange(n, device=device)[None]
    pad = torch.zeros(1, n, dtype=torch.bool, device=device)

    def run():
        policy.zero_grad(set_to_none=True)
        policy.encode(tokens, None, timestep, pad).square().mean().backward()

    seconds, peak = _timed_peak(run, repeats, device)
    params = backbone_parameters(policy)
    return {"seconds": seconds, "peak_bytes": peak, "kv_bytes": None, "params": params,
            "seconds_per_param": seconds / params, "peak_bytes_per_param": peak / params}


def _mask_skip(arch: str, n: int, s: EfficiencySettings) -> dict | None:
    """Hybrid attention trains with a dense (L, L) boolean mask; skip sizes it cannot hold."""
    if arch != "hybrid":
        return None
    tokens = n * (2 + 2 * s.tokens_per_camera)
    if tokens * tokens * 3 <= s.max_mask_bytes:  # mask + two temporaries
        return None
    return {"seconds": None, "peak_bytes": None, "kv_bytes": None,
            "skipped": f"dense mask for {tokens} tokens exceeds max_mask_bytes={s.max_mask_bytes:.0e}"}


def _record(arch, n, cfg, protocol, result, params, **extra) -> dict:
    rec = {"arch": arch, "n": n, "tokens_per_step": cfg.tokens_per_step, "protocol": protocol,
           "seconds": result["seconds"], "peak_bytes": result["peak_bytes"], "kv_bytes": result["kv_bytes"],
           "params": result.get("params", params)}
    rec.update({k: v for k, v in result.items() if k not in rec})
    rec.update(extra)
    return rec


def run_efficiency(settings: EfficiencySettings, progress=print) -> dict:
    with attention_impl(settings.attention):
        return _run_efficiency(settings, progress)


def _run_efficiency(settings: EfficiencySettings, progress=print) -> dict:
    torch.set_num_threads(settings.threads)
    device = torch.device(settings.device)
    records = []
    stream_tpc = settings.stream_tokens_per_camera or settings.tokens_per_camera
    for n in settings.memory_steps:
        for arch in settings.archs:
            if "stream" in settings.protocols:
                policy = build(arch, tokens_per_camera=stream_tpc, memory_steps=n).to(device).eval()
                with torch.no_grad():
                    r = measure_stream(policy, n, settings.stream_steps, device)
                records.append(_record(arch, n, policy.config, "stream", r, policy.num_parameters(),
                                       steps=settings.stream_steps))
                progress(f"stream      {arch:<8s} n={n:<4d} {r['seconds'] * 1e3:9.2f} ms/step  kv {r['kv_bytes'] / 2**20:9.2f} MiB")
                del policy
            skip = _mask_skip(arch, n, settings)
            if "train" in settings.protocols:
                policy = build(arch, tokens_per_camera=settings.tokens_per_camera, memory_steps=n).to(device)
                r = skip or measure_train(policy, n, settings.train_repeats, device)
                records.append(_record(arch, n, policy.config, "train", r, policy.num_parameters(),
                                       repeats=settings.train_repeats, batch_size=1))
                progress(f"train       {arch:<8s} n={n:<4d} " + (skip["skipped"] if skip else
                         f"{r['seconds']:9.3f} s/iter   peak {r['peak_bytes'] / 2**20:9.1f} MiB"))
                del policy
            if "unit-block" in settings.protocols:
                unit = unit_policy(arch, settings.tokens_per_camera, n).to(device)
                r = skip or measure_unit_block(unit, n, settings.unit_repeats, device)
                records.append(_record(arch, n, unit.config, "unit-block", r, backbone_parameters(unit),
                                       repeats=settings.unit_repeats))
                progress(f"unit-block  {arch:<8s} n={n:<4d} " + (skip["skipped"] if skip else
                         f"{r['seconds']:9.3f} s/run    peak {r['peak_bytes'] / 2**20:9.1f} MiB  params {r['params']:,d}"))
                del unit
    if settings.other_policies and "stream" in settings.protocols:
        # every registered policy at its default size (16 tokens per camera), streaming at n=max
        n = max(settings.memory_steps)
        for arch in available_policies():
            over = {} if arch == "prism-nomem" else {"memory_steps": n}
            policy = make_policy(arch, **over).to(device).eval()
            try:
                with torch.no_grad():
                    r = measure_stream(policy, n, settings.stream_steps, device)
            except Exception as e:  # a baseline that cannot stream this way is reported, not hidden
                progress(f"stream      {arch:<16s} failed: {e}")
                records.append({"arch": arch, "n": n, "protocol": "stream", "config": "default", "error": str(e)})
                continue
            records.append(_record(arch, n, policy.config, "stream", r, policy.num_parameters(),
                                   steps=settings.stream_steps, config="default"))
            progress(f"stream      {arch:<16s} n={n:<4d} {r['seconds'] * 1e3:9.2f} ms/step  "
                     f"kv {r['kv_bytes'] / 2**20:9.3f} MiB  (default size)")
    return {"benchmark": "efficiency", "device": describe_device(device), "threads": settings.threads,
            "load_average_at_start": _loadavg(), "torch": torch.__version__, "settings": asdict(settings),
            "records": records, "summary": summarize(records)}


def _loadavg():
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def describe_device(device) -> str:
    if torch.device(device).type == "cuda":
        return torch.cuda.get_device_name(device)
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"cpu: {cpu} ({os.cpu_count()} cores visible)"


def _get(records, arch, n, protocol, config=None):
    return next((r for r in records if r["arch"] == arch and r["n"] == n and r["protocol"] == protocol
                 and r.get("config") == config), None)


def summarize(records: list[dict]) -> dict:
    """Ratios PRISM / full at the largest n, and streaming flatness of PRISM."""
    ns = sorted({r["n"] for r in records if r["arch"] == "prism"})
    if not ns:
        return {}
    n, out = ns[-1], {"n": ns[-1]}
    pairs = {"stream_time_ratio": ("stream", "seconds"), "stream_kv_ratio": ("stream", "kv_bytes"),
             "train_time_ratio": ("train", "seconds"), "train_memory_ratio": ("train", "peak_bytes"),
             "unit_time_per_param_ratio": ("unit-block", "seconds_per_param"),
             "unit_memory_per_param_ratio": ("unit-block", "peak_bytes_per_param"),
             "unit_time_ratio": ("unit-block", "seconds"), "unit_memory_ratio": ("unit-block", "peak_bytes")}
    for key, (protocol, field_name) in pairs.items():
        a, b = _get(records, "prism", n, protocol), _get(records, "full", n, protocol)
        if a and b and a.get(field_name) and b.get(field_name):
            out[key] = a[field_name] / b[field_name]
    s_small = _get(records, "prism", min(ns, key=lambda v: abs(v - 8)), "stream")
    s_big = _get(records, "prism", n, "stream")
    if s_small and s_big:
        out["prism_stream_flatness"] = s_big["seconds"] / s_small["seconds"]
        out["prism_stream_flatness_between"] = [s_small["n"], n]
        out["prism_stream_ms"] = s_big["seconds"] * 1e3
    default = _get(records, "prism", n, "stream", config="default")
    if default:
        out["default_prism_stream_ms"] = default["seconds"] * 1e3
    return out


def plot_ratios(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = result["records"]
    panels = [("stream", "seconds", "streaming time / step"), ("stream", "kv_bytes", "KV-cache bytes"),
              ("train", "seconds", "train fwd+bwd time"), ("train", "peak_bytes", "train peak memory"),
              ("unit-block", "seconds_per_param", "unit block: time / param"),
              ("unit-block", "peak_bytes_per_param", "unit block: memory / param")]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, (protocol, fld, title) in zip(axes.flat, panels):
        for arch in [a for a in result["settings"]["archs"] if a != "full"]:  # noqa: B007
            xs, ys = [], []
            for n in result["settings"]["memory_steps"]:
                a, b = _get(recs, arch, n, protocol), _get(recs, "full", n, protocol)
                if a and b and a.get(fld) and b.get(fld):
                    xs.append(n)
                    ys.append(a[fld] / b[fld])
            if xs:
                ax.plot(xs, ys, marker="o", label=f"{arch} / full")
        ax.axhline(1.0, color="gray", lw=0.8, ls="--")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("memory n (steps)")
        ax.set_title(title)
        if ax.get_lines()[1:]:
            ax.legend(fontsize=8)
    tps = sorted({r["tokens_per_step"] for r in recs if r["arch"] in ("prism", "full")})
    fig.suptitle(f"Cost relative to full attention (tokens/step {tps}, {result['device']}, "
                 f"{result['threads']} thread(s))", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_result(result: dict, json_path: Path) -> Path:
    json_path = Path(json_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(result, indent=2))
    png = json_path.with_suffix(".png")
    plot_ratios(result, png)
    return png
