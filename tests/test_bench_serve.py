"""tail-bench serve end to end, cut short: real tail-serve processes (batched and naive) over
Zenoh on loopback, every figure of the JSON line present and sane. No timing is asserted:
speed targets live in the benchmark's output, not in tests."""
from __future__ import annotations

import json
import math

from bench.serve import main


def test_serve_bench_prints_every_figure(capsys, tmp_path):
    rc = main(["--preset", "small", "--json", "--runs", "2", "--seconds", "0.3", "--latency-requests", "10",
               "--swaps", "2", "--threads", "1", "--work-dir", str(tmp_path), "--histogram", str(tmp_path / "lat.png")])
    assert rc == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("p50_ms", "p99_ms", "hetero_over_homo", "speedup_vs_naive", "swap_visible_ms"):
        assert math.isfinite(result[key]) and result[key] > 0, (key, result[key])
    assert len(result["p50_runs_ms"]) == 2
    assert set(result["throughput"]) == {"1", "4", "16"} and all(v > 0 for v in result["throughput"].values())
    assert result["swap_failed"] == 0 and result["swap_requests"] > 0
    assert result["gflop_per_action"] > 0 and 0 < result["fraction_of_float32_matmul_rate"] < 1
    assert result["histogram"] == str(tmp_path / "lat.png") and (tmp_path / "lat.png").stat().st_size > 0


def test_serve_bench_set_overrides_the_served_base(capsys, tmp_path):
    from policy.checkpoint import load_base

    rc = main(["--preset", "small", "--only", "latency", "--json", "--runs", "1", "--latency-requests", "5",
               "--threads", "1", "--work-dir", str(tmp_path), "--set", "vision_stem=patch", "--set", "vision_pool=cls"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["set"] == ["vision_stem=patch", "vision_pool=cls"] and result["p50_ms"] > 0
    model, _ = load_base(tmp_path / "base.safetensors")
    assert (model.cfg.vision_stem, model.cfg.vision_pool) == ("patch", "cls")
    assert main(["--set", "no_such_field=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no_such_field" in err
