"""tail-bench gpu: the figures that need a CUDA device, in one JSON file (scripts/gpu-check.sh
sets up a venv with a CUDA torch and runs this). Parts, each bounded in time; one that fails
is recorded with its one-line reason and the others still run:

  serve      the paper preset served in bfloat16 by tail-serve over 8 LoRA adapters: p50/p99
             per action with 1 client and with 16 clients (2 per adapter), replies/s at 16.
             tail-serve computes on the CPU (it has no CUDA path yet): these are the GPU
             host's CPU figures, and the JSON says so (serve_compute_device).
  capacity   tail-bench serve --capacity at the paper preset, bfloat16, 16 adapter files.
  train      tail-bench train --device cuda, paper preset, LoRA and FFT (windows path, bf16):
             samples/s and peak GPU memory (the paper: LoRA needs 23% less).
  continual  tail-train continual on a tiny base and synthetic demos (LoRA and FFT, 2 suites,
             2 epochs, no simulation), on CUDA: it finishes and its losses are finite.

On a machine without CUDA it refuses in one line (exit 3).

    tail-bench gpu --out results/gpu/gpu-check.json
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from toolbox import command_line
from toolbox.hardware import cpu_model

ROOT = Path(__file__).resolve().parent.parent
TINY = ["image_size=32", "patch_size=16", "vision_width=32", "vision_layers=1", "vision_heads=2", "text_width=32",
        "text_layers=1", "text_heads=2", "embed_dim=32", "state_width=16", "film_hidden=16", "n_embd=32",
        "n_layer=2", "n_head=2", "head_hidden=32", "dropout=0.0"]


def say(msg: str) -> None:
    print(f"[gpu check] {msg}", file=sys.stderr, flush=True)


def one_line(exc: BaseException | str) -> str:
    return " ".join(str(exc).split())[:300] or type(exc).__name__


def serve_part(root: Path, clients_seconds: float) -> dict:
    from bench.serve import Bench, build_parser, latency, make_files, pct, start_server

    args = build_parser().parse_args(["--preset", "paper", "--dtype", "bfloat16"])
    files = make_files(root, "paper", 8)
    proc, client = start_server(files, root, "gpu", args, ["--max-batch", "16"])
    try:
        bench = Bench(client, client.health()["image_size"])
        one = latency(bench, 100, 3)
        sixteen = [f"ad{i % 8}" for i in range(16)]
        bench.load(sixteen, 2.0)                                      # warm-up: sessions, stacked weights
        load = bench.load(sixteen, clients_seconds)
        return {"serve_compute_device": "cpu (tail-serve has no CUDA path)", "dtype": "bfloat16", "adapters": 8,
                "p50_ms_1_client": one["p50_ms"], "p99_ms_1_client": one["p99_ms"],
                "p50_ms_16_clients": round(pct(load.latencies_ms, 0.5), 2),
                "p99_ms_16_clients": round(pct(load.latencies_ms, 0.99), 2),
                "replies_per_s_16_clients": round(load.throughput, 1), "failed": load.failures}
    finally:
        client.close()
        proc.stop()


def capacity_part(root: Path, budget_s: float) -> dict:
    from bench.capacity import run
    from bench.serve import build_parser

    args = build_parser().parse_args(["--capacity", "--preset", "paper", "--dtype", "bfloat16", "--adapters", "16",
                                      "--start-robots", "1", "--max-robots", "256", "--level-seconds", "5",
                                      "--warmup-seconds", "1", "--max-seconds", str(max(30.0, budget_s)),
                                      "--plot", str(root / "capacity.png")])
    result = run(args, root)
    keep = ("robots_at_rate", "capped_at_max_robots", "stopped_by_max_seconds", "robots_per_server_core",
            "server_cpu_ms_per_reply", "generator_cpu_ms_per_request", "rate_hz", "adapters", "levels")
    return {k: result.get(k) for k in keep}


def run_child(cmd: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=max(10.0, timeout_s),
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))


def train_part(timeout_s: float) -> dict:
    done = run_child([sys.executable, "-m", "bench.train", "--preset", "paper", "--methods", "lora", "--paths",
                      "windows", "--steps", "5", "--warmup", "2", "--device", "cuda", "--precision", "bf16",
                      "--json"], timeout_s)
    if done.returncode != 0:
        raise RuntimeError((done.stderr.strip().splitlines() or ["no output"])[-1])
    rows = {r["method"]: r for r in json.loads(done.stdout.strip().splitlines()[-1])["methods"]}
    keep = ("samples_per_s", "step_s", "peak_cuda_mib", "peak_rss_mib", "trainable_params", "batch_size")
    out = {m: {k: rows[m].get(k) for k in keep} for m in ("fft", "lora")}
    out["lora_cuda_memory_saving_vs_fft_pct"] = rows["lora"].get("cuda_memory_saving_vs_fft_pct")
    out["lora_samples_per_s_vs_fft"] = rows["lora"].get("throughput_vs_fft")
    return out


def numbers(x):
    """Every number in nested lists and dicts (a curriculum's losses: per method, per stage, per epoch)."""
    if isinstance(x, dict):
        x = list(x.values())
    if isinstance(x, list):
        for v in x:
            yield from numbers(v)
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield float(x)


def continual_part(root: Path, timeout_s: float) -> dict:
    from trainer.synthetic import write_suite

    for i, suite in enumerate(("spatial", "goal")):
        write_suite(root / "demos", suite, n_tasks=1, n_demos=4, steps=8, image_size=32, seed=i)
    base = root / "base.safetensors"
    init = run_child([sys.executable, "-m", "trainer", "init", "--preset", "small", "--out", str(base),
                      *sum((["--set", kv] for kv in TINY), [])], 120)
    if init.returncode != 0:
        raise RuntimeError("tail-train init: " + (init.stderr.strip().splitlines() or ["no output"])[-1])
    t0 = time.perf_counter()
    done = run_child([sys.executable, "-m", "trainer", "continual", "--suites", "spatial,goal", "--methods",
                      "lora,fft", "--data", str(root / "demos"), "--out-dir", str(root / "cl"), "--base", str(base),
                      "--epochs", "2", "--eval-every", "1", "--eval-episodes", "0", "--batch-size", "8",
                      "--no-progress", "--precision", "bf16"], timeout_s)
    if done.returncode != 0:
        raise RuntimeError("tail-train continual: " + (done.stderr.strip().splitlines() or ["no output"])[-1])
    results = json.loads((root / "cl" / "results.json").read_text())
    losses = {m: r.get("train_loss") for m, r in results["methods"].items()}
    flat = list(numbers(losses))
    return {"seconds": round(time.perf_counter() - t0, 1), "methods": sorted(losses),
            "losses_finite": bool(flat) and all(math.isfinite(v) for v in flat), "train_loss": losses}


def build_parser():
    p = command_line.parser("tail-bench gpu", __doc__)
    p.add_argument("--out", default=None, help="the JSON file (default results/gpu/gpu-check-<UTC time>.json)")
    p.add_argument("--budget-s", type=float, default=420.0, help="seconds for all parts together")
    p.add_argument("--work-dir", help="keep the bases, adapters and logs here (default: a temporary folder)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import torch

    if not torch.cuda.is_available():
        print(f"tail-bench gpu: no CUDA device (torch {torch.__version__} sees none); run it on a CUDA machine",
              file=sys.stderr)
        return 3
    start = time.perf_counter()
    left = lambda: args.budget_s - (time.perf_counter() - start)  # noqa: E731
    out_path = Path(args.out or ROOT / "results" / "gpu" / f"gpu-check-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.json")
    result: dict = {"benchmark": "gpu_check", "gpu": torch.cuda.get_device_name(0), "torch": torch.__version__,
                    "cuda": torch.version.cuda, "cpu": cpu_model(), "cpu_count": os.cpu_count(),
                    "started_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}
    with tempfile.TemporaryDirectory(prefix="tail-gpu-check-") as tmp:
        work = Path(args.work_dir or tmp)
        # (name, share of the budget): the slow CPU-served parts get a fixed share, not all that is left
        parts = [("train", lambda: train_part(min(150.0, left()))),
                 ("continual", lambda: continual_part(work / "continual", min(90.0, left()))),
                 ("serve", lambda: serve_part(work / "serve", 10.0)),
                 ("capacity", lambda: capacity_part(work / "capacity", left() - 60.0))]
        for name, part in parts:
            if left() < 30:
                result[name] = {"error": "skipped: the time budget was spent"}
                continue
            (work / name).mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            say(f"{name} ({left():.0f} s left)")
            try:
                result[name] = part()
            except (RuntimeError, OSError, ValueError, KeyError, subprocess.TimeoutExpired) as exc:
                result[name] = {"error": one_line(exc)}
            result[name]["part_s"] = round(time.perf_counter() - t0, 1)
    result["total_s"] = round(time.perf_counter() - start, 1)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=1) + "\n")
    say(f"wrote {out_path}")
    print(json.dumps(result))
    return 0 if all("error" not in result[n] for n, _ in parts) else 1


if __name__ == "__main__":
    sys.exit(main())
