"""The benchmarks at toy size: the records they promise (efficiency for both attention kernels, evaluator inference cost)."""

from __future__ import annotations

import json

import pytest


@pytest.mark.parametrize("attention", ["sdpa", "math"])
def test_efficiency_benchmark_writes_records_and_plot(tmp_path, attention):
    from prism.cli import main

    out = tmp_path / "eff.json"
    assert main(["bench", "efficiency", "--json", str(out), "--n", "2", "8", "--tokens-per-camera", "2",
                 "--no-other-policies", "--attention", attention]) == 0
    data = json.loads(out.read_text())
    assert data["settings"]["attention"] == attention and data["device"]
    recs = data["records"]
    for arch in ("prism", "full", "hybrid"):
        for protocol in ("stream", "train", "unit-block"):
            for n in (2, 8):
                r = [x for x in recs if (x["arch"], x["protocol"], x["n"]) == (arch, protocol, n)]
                assert len(r) == 1, (arch, protocol, n)
                r = r[0]
                assert set(r) >= {"arch", "n", "tokens_per_step", "protocol", "seconds", "peak_bytes", "kv_bytes",
                                  "params"}
                assert r["tokens_per_step"] == 6 and r["seconds"] > 0
    kv = {x["arch"]: x["kv_bytes"] for x in recs if x["protocol"] == "stream" and x["n"] == 8}
    assert kv["prism"] < kv["full"]  # PRISM caches compressed tokens, full caches every token
    assert out.with_suffix(".png").stat().st_size > 0


def test_eval_inference_benchmark_times_both_modes_and_refuses_bad_arguments(tmp_path):
    """benchmarks/bench_eval_inference.py: a row per mode and environment count, saved with its plot."""
    from _benchmark_helpers import load_benchmark

    bench = load_benchmark("bench_eval_inference")
    out, png = tmp_path / "cost.json", tmp_path / "cost.png"
    result = bench.main(["--envs", "1", "3", "--fill", "2", "--calls", "1", "--repeats", "1",
                         "--out", str(out), "--plot", str(png)])
    cells = {(r["num_envs"], r["batched"]) for r in result["rows"]}
    assert cells == {(1, False), (1, True), (3, False), (3, True)}
    assert all(r["seconds_per_call"] > 0 for r in result["rows"])
    assert json.loads(out.read_text())["ratio_alone_over_batched"].keys() == {"1", "3"}
    assert png.stat().st_size > 0
    with pytest.raises(SystemExit):
        bench.main(["--envs", "0"])


def test_env_worker_reuse_benchmark_times_fresh_and_kept_workers(tmp_path):
    """benchmarks/bench_env_worker_reuse.py: the same expert evaluation with fresh and with kept workers."""
    from _benchmark_helpers import load_benchmark

    bench = load_benchmark("bench_env_worker_reuse")
    out = tmp_path / "reuse.json"
    result = bench.main(["--repeats", "1", "--out", str(out)])
    assert [r["workers"] for r in result["rows"]] == ["fresh", "kept"]
    assert all(r["seconds"] > 0 and r["steps"] > 0 for r in result["rows"])
    assert result["rows"][0]["steps"] == result["rows"][1]["steps"]  # the same trial either way
    assert json.loads(out.read_text())["mean_seconds"].keys() == {"fresh", "kept"}
    with pytest.raises(SystemExit):
        bench.main(["--num-envs", "0"])
