"""The efficiency benchmark at toy size: the records it promises, for both attention kernels."""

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
