"""tail-bench serve: latency, throughput, cross-adapter batching and hot-swap figures of tail-serve.

Everything is measured in one run against real `tail-serve` processes over Zenoh on
loopback: a batched server and a `--naive` one, both on the same base and the same 8 LoRA
adapters. The naive server is the same program with the same model code, session token
cache and instruction cache, minus cross-request batching and resident per-adapter
weights: one request at a time, and before each one the request's adapter tensors are
copied into the single adapter slot the model reads (server/engine/naive.py, NaiveEngine).
Clients are threads in this process stepping their own episodes (the server keeps each
session's last 8 step tokens, so a step encodes one new frame). Latency (1 client) and
throughput figures are medians over --runs runs (of --latency-requests steps, or of
--seconds each); `cpu_ms_per_request_16` is the CPU time per reply of this load generator
and of each server process at 16 clients (they share the machine's cores, so the
generator's own cost is part of every throughput figure). `engine_speedup_vs_naive` is the
same comparison in this process without Zenoh (bench/serve_engine.py): the ceiling of the
served ratio.

    tail-bench serve --preset small --json
    tail-bench serve --preset small --only latency --histogram latency.png
    tail-bench serve --preset paper --dtype bfloat16 --only latency --json
    tail-bench serve --scale --preset small --json        (1,000 adapter files: bench/serve_scale.py)
    tail-bench serve --capacity --preset small --json     (robots at 10 Hz, open loop: bench/capacity.py)
    tail-bench serve --capacity --rate 20 --robots 4,8,16 --plot capacity.png
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from toolbox import command_line
from policy.config import PRESETS, parse_overrides, preset
from toolbox.hardware import cpu_model, native_bf16
from tail_client.client import PolicyClient, PolicyError
from tail_client.protocol import ActRequest
from bench.server_run import pct, process_cpu_s, start_server  # noqa: F401 (the benches import them from here too)
from bench.testkit import make_adapter, make_base, observation

N_ADAPTERS = 8
TARGETS = {"p50_ms": "<= 5", "hetero_over_homo": ">= 0.8", "speedup_vs_naive": ">= 3",
           "swap_visible_ms": "<= 1000", "swap_failed": "== 0"}


def say(msg: str) -> None:
    print(f"[serve bench] {msg}", file=sys.stderr, flush=True)


@dataclass
class Load:
    """Result of one load phase."""
    seconds: float
    replies: int = 0
    failures: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    batch_sizes: list[int] = field(default_factory=list)
    server_ms: list[float] = field(default_factory=list)
    compute_ms: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    @property
    def throughput(self) -> float:
        return self.replies / self.seconds


class Bench:
    def __init__(self, client: PolicyClient, image_size: int, seed: int = 0):
        self.client = client
        rng = np.random.default_rng(seed)
        self.obs = [observation(rng, image_size) for _ in range(16)]
        self.version_seen: dict[tuple[str, int], float] = {}   # (adapter, version) -> first reply time
        self._lock = threading.Lock()

    def _client_loop(self, adapter: str, deadline: float, out: Load, count: int | None,
                     stop: threading.Event | None = None) -> None:
        session, step, done = uuid.uuid4().hex[:12], 0, 0
        while (time.perf_counter() < deadline and (count is None or done < count)
               and not (stop is not None and stop.is_set())):
            images, state = self.obs[(step + hash(session)) % len(self.obs)]
            req = ActRequest(adapter, session, step, images, state, "put the bowl on the plate",
                             reset=step == 0, client_time_ns=time.time_ns())
            start = time.perf_counter()
            try:
                reply = self.client.act(req, timeout_s=5.0)
            except PolicyError as exc:
                with self._lock:
                    out.failures += 1
                    out.errors.append(str(exc)[:200])
                step = 0  # start a fresh episode after a failure
                continue
            now = time.perf_counter()
            with self._lock:
                out.replies += 1
                out.latencies_ms.append((now - start) * 1000)
                out.batch_sizes.append(reply.batch_size)
                out.server_ms.append(reply.server_ms)
                out.compute_ms.append(reply.compute_ms)
                self.version_seen.setdefault((reply.adapter_id, reply.adapter_version), now)
            step += 1
            done += 1

    def load(self, adapters: list[str], seconds: float, count: int | None = None) -> Load:
        """len(adapters) concurrent clients, client i on adapters[i], for `seconds` (or `count` each)."""
        out = Load(seconds)
        deadline = time.perf_counter() + seconds
        threads = [threading.Thread(target=self._client_loop, args=(a, deadline, out, count), daemon=True)
                   for a in adapters]
        start = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        out.seconds = time.perf_counter() - start
        return out




def median_throughput(bench: Bench, adapters: list[str], seconds: float, runs: int) -> tuple[float, list[Load]]:
    bench.load(adapters, min(1.0, seconds))  # warm-up: sessions, task cache, stacked weights
    loads = [bench.load(adapters, seconds) for _ in range(runs)]
    return statistics.median(l.throughput for l in loads), loads


def matmul_gflops(dtype: str = "bfloat16", n: int = 2048, repeats: int = 5) -> float:
    """Best-of-`repeats` n x n matmul rate now: the machine's peak, or what others leave of it."""
    import torch

    dt = getattr(torch, dtype)
    a, b = torch.randn(n, n, dtype=dt), torch.randn(n, n, dtype=dt)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best / 1e9


def flops_per_action(base: Path) -> float:
    """FLOPs of one served step: encode the new frame, decode a full 8-step window (task cached)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from policy.checkpoint import load_base

    model, _ = load_base(base)
    cfg = model.cfg
    with torch.inference_mode():
        task = model.encode_task(model.tokenize(["put the bowl on the plate"]))
        images = torch.rand(1, cfg.n_views, 3, cfg.image_size, cfg.image_size)
        with FlopCounterMode(display=False) as counter:
            token = model.encode_step(images, torch.zeros(1, 9), task)
            model.decode(token[:, None].expand(1, cfg.context, -1).contiguous())
    return float(counter.get_total_flops())


def make_files(root: Path, preset_name: str, n_adapters: int = N_ADAPTERS, overrides: dict | None = None) -> dict:
    say(f"writing a {preset_name} base{f' with {overrides}' if overrides else ''} and {n_adapters} LoRA adapters under {root}")
    folder, spare = root / "adapters", root / "spare"
    folder.mkdir()
    spare.mkdir()
    model, fp = make_base(root / "base.safetensors", preset_name, overrides=overrides)
    for i in range(n_adapters):
        make_adapter(folder / f"ad{i}.safetensors", model, fp, "lora", seed=100 + i)
    for v in range(2 if n_adapters == N_ADAPTERS else 0):
        make_adapter(spare / f"swap{v}.safetensors", model, fp, "lora", seed=200 + v)
    return {"base": root / "base.safetensors", "folder": folder, "spare": spare}




def swap_phase(bench: Bench, files: dict, adapters: list[str], swaps: int) -> tuple[list[float], Load]:
    """Replace ad0 `swaps` times under load; -> (visible ms per swap, the load's result)."""
    target = files["folder"] / "ad0.safetensors"
    version = bench.client.adapters()["adapters"]
    version = next(row["version"] for row in version if row["id"] == "ad0")
    out, stop = Load(0.0), threading.Event()
    threads = [threading.Thread(target=bench._client_loop, args=(a, float("inf"), out, None, stop), daemon=True)
               for a in adapters]
    for t in threads:
        t.start()
    visible = []
    start = time.perf_counter()
    for i in range(swaps):
        src = files["spare"] / f"swap{i % 2}.safetensors"
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_bytes(src.read_bytes())
        t0 = time.perf_counter()
        os.replace(tmp, target)
        version += 1
        while ("ad0", version) not in bench.version_seen and time.perf_counter() - t0 < 5.0:
            time.sleep(0.002)
        seen = bench.version_seen.get(("ad0", version))
        visible.append((seen - t0) * 1000 if seen is not None else float("inf"))
        time.sleep(0.05)
    out.seconds = time.perf_counter() - start
    stop.set()
    for t in threads:
        t.join(timeout=30)
    return visible, out


def latency(bench: Bench, requests: int, runs: int, samples: list[float] | None = None) -> dict:
    """1 client: p50/p99 of each of `runs` runs of `requests` steps; the medians over runs.
    Every latency is appended to `samples` when given (the histogram)."""
    bench.load(["ad0"], 1.0)
    graph_steps_before = bench.client.health().get("graph_steps", 0)
    per_run = []
    for _ in range(runs):
        lat = bench.load(["ad0"], 3600, count=requests)
        if samples is not None:
            samples.extend(lat.latencies_ms)
        per_run.append({"p50": pct(lat.latencies_ms, 0.5), "p99": pct(lat.latencies_ms, 0.99),
                        "server": pct(lat.server_ms, 0.5), "compute": pct(lat.compute_ms, 0.5)})
    med = {k: round(statistics.median(r[k] for r in per_run), 2) for k in per_run[0]}
    out = {"p50_ms": med["p50"], "p99_ms": med["p99"], "server_p50_ms": med["server"],
           "compute_p50_ms": med["compute"], "p50_runs_ms": [round(r["p50"], 2) for r in per_run]}
    # of the measured steps, how many the adapter's step graph served (server/engine/step_graph.py)
    out["graph_steps"] = bench.client.health().get("graph_steps", 0) - graph_steps_before
    out["latency_steps"] = requests * runs
    say(f"1 client: p50 {out['p50_ms']} ms (runs: {out['p50_runs_ms']}), p99 {out['p99_ms']} ms "
        f"(in the server {out['server_p50_ms']} ms, forward {out['compute_p50_ms']} ms)")
    return out




def paired_runs(bench: Bench, naive: Bench, runs: int, seconds: float, pids: dict | None = None) -> dict:
    """16 clients: 8 adapters vs one adapter vs the naive server, interleaved run by run so
    that the ratios compare loads that saw the same machine (others share its cores).

    Also the CPU time per request of the load generator (this process: 16 client threads
    and their Zenoh session) and of each server process, which share the machine's cores."""
    hetero_clients = [f"ad{i % N_ADAPTERS}" for i in range(16)]
    phases = {"hetero": (bench, hetero_clients), "homo": (bench, ["ad0"] * 16), "naive": (naive, hetero_clients)}
    pids = pids or {}
    server_pid = {"hetero": pids.get("batched"), "homo": pids.get("batched"), "naive": pids.get("naive")}
    for b, clients in phases.values():
        b.load(clients, min(1.0, seconds))  # warm-up: sessions, task cache, stacked weights
    rates: dict[str, list[float]] = {k: [] for k in phases}
    cpu = {k: {"client": 0.0, "server": 0.0, "replies": 0} for k in phases}
    batches: list[int] = []
    for r in range(runs):
        for name, (b, clients) in phases.items():
            c0, s0 = process_cpu_s(), process_cpu_s(server_pid[name]) if server_pid[name] else float("nan")
            load = b.load(clients, seconds)
            c1, s1 = process_cpu_s(), process_cpu_s(server_pid[name]) if server_pid[name] else float("nan")
            cpu[name]["client"] += c1 - c0
            cpu[name]["server"] += s1 - s0
            cpu[name]["replies"] += load.replies
            rates[name].append(load.throughput)
            if name == "hetero":
                batches += load.batch_sizes
        say(f"run {r + 1}/{runs}: 16 clients over 8 adapters {rates['hetero'][-1]:.1f} req/s, on one adapter "
            f"{rates['homo'][-1]:.1f}, naive server {rates['naive'][-1]:.1f}")
    ratio = lambda a, b: statistics.median(x / y for x, y in zip(rates[a], rates[b]))  # noqa: E731
    per_req = lambda name, who: round(1000 * cpu[name][who] / max(1, cpu[name]["replies"]), 3)  # noqa: E731
    return {"cpu_ms_per_request_16": {"client": per_req("hetero", "client"), "server": per_req("hetero", "server"),
                                      "naive_client": per_req("naive", "client"),
                                      "naive_server": per_req("naive", "server")},
            "throughput_16": round(statistics.median(rates["hetero"]), 1),
            "throughput_homo_16": round(statistics.median(rates["homo"]), 1),
            "throughput_naive_16": round(statistics.median(rates["naive"]), 1),
            "mean_batch_16": round(float(np.mean(batches)), 2),
            "hetero_over_homo": round(ratio("hetero", "homo"), 3),
            "speedup_vs_naive": round(ratio("hetero", "naive"), 2)}


def in_work_dir(args: argparse.Namespace, run_in) -> dict:
    """run_in(args, root) in --work-dir, kept (the base, adapter files, server logs), or in a
    temporary folder removed afterwards (a --scale run writes ~1 GB of adapter files)."""
    if args.work_dir:
        root = Path(args.work_dir)
        root.mkdir(parents=True, exist_ok=True)
        return run_in(args, root)
    with tempfile.TemporaryDirectory(prefix="tail-bench-serve-") as tmp:
        return run_in(args, Path(tmp))


def run(args: argparse.Namespace, root: Path) -> dict:
    latency_only = args.only == "latency"
    files = make_files(root, args.preset, 1 if latency_only else N_ADAPTERS, parse_overrides(args.set))
    result: dict = {"preset": args.preset, **({"set": args.set} if args.set else {}), "dtype": args.dtype,
                    "max_batch": args.max_batch, "runs": args.runs, "seconds_per_run": args.seconds,
                    "cpu_count": os.cpu_count(), "cpu": cpu_model(), "native_bf16": native_bf16(),
                    "load_avg_before": round(os.getloadavg()[0], 2),
                    f"{args.dtype}_matmul_gflops_before": round(matmul_gflops(args.dtype), 1)}
    servers = [start_server(files, root, "batched", args, ["--max-batch", str(args.max_batch)])]
    try:
        if not latency_only:
            servers.append(start_server(files, root, "naive", args, ["--naive"]))
        client = servers[0][1]
        image_size = client.health()["image_size"]
        bench = Bench(client, image_size)
        samples: list[float] = []
        result.update(latency(bench, args.latency_requests, args.runs, samples))
        if args.histogram:
            from bench.plots import latency_histogram

            latency_histogram(args.histogram, samples, f"tail-serve, 1 client, {args.preset} preset, {args.dtype}, "
                                                       f"{args.runs} runs: p50 {result['p50_ms']} ms and p99 "
                                                       f"{result['p99_ms']} ms are medians over the runs")
            result["histogram"] = str(args.histogram)
        if not latency_only:
            result["throughput"] = {}
            for n in (1, 4):
                rate, _ = median_throughput(bench, [f"ad{i}" for i in range(n)], args.seconds, args.runs)
                result["throughput"][str(n)] = round(rate, 1)
                say(f"{n} client(s) over {n} adapter(s): {rate:.1f} req/s")
            paired = paired_runs(bench, Bench(servers[1][1], image_size), args.runs, args.seconds,
                                 pids={"batched": servers[0][0].proc.pid, "naive": servers[1][0].proc.pid})
            result["throughput"]["16"] = paired.pop("throughput_16")
            result.update(paired)
            say(f"replacing ad0 {args.swaps} times under 16-client load")
            visible, swap_load = swap_phase(bench, files, [f"ad{i % N_ADAPTERS}" for i in range(16)], args.swaps)
            result["swap_visible_ms"] = round(statistics.median(visible), 1)
            result["swap_visible_max_ms"] = round(max(visible), 1)
            result["swap_failed"] = swap_load.failures + sum(1 for v in visible if v == float("inf"))
            result["swap_requests"] = swap_load.replies
            if swap_load.errors:
                result["swap_errors"] = swap_load.errors[:3]
    finally:
        for proc, client in servers:
            client.close()
            proc.stop()
    if not latency_only:  # the same comparison without Zenoh: what the served ratio is bounded by
        from bench.serve_engine import engine_ceiling

        result.update(engine_ceiling(files["base"], files["folder"], [f"ad{i}" for i in range(N_ADAPTERS)],
                                     args.dtype, threads=args.threads))
        say(f"in-process engines: {result['engine_ms_per_request']} ms per request, "
            f"{result['engine_speedup_vs_naive']}x")
    result["load_avg_after"] = round(os.getloadavg()[0], 2)
    peak = matmul_gflops(args.dtype)
    result[f"{args.dtype}_matmul_gflops_after"] = round(peak, 1)
    flops = flops_per_action(files["base"])  # to read the figures against the machine's compute
    result["gflop_per_action"] = round(flops / 1e9, 3)
    achieved = flops / (result["p50_ms"] / 1000) / 1e9
    result["gflops_at_p50_1_client"] = round(achieved, 1)
    result[f"fraction_of_{args.dtype}_matmul_rate"] = round(achieved / peak, 4)
    if not latency_only:
        result["gflops_at_16_clients"] = round(result["throughput"]["16"] * flops / 1e9, 1)
        result["targets"] = TARGETS
    return result


def build_parser() -> argparse.ArgumentParser:
    p = command_line.parser("tail-bench serve", __doc__)
    p.add_argument("--preset", choices=sorted(PRESETS), default="small", help="model preset of the served base")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field of the preset for the served base (repeatable), e.g. vision_stem=patch")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32", help="the server's compute dtype")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last stdout line")
    p.add_argument("--runs", type=int, default=3, help="runs per latency and throughput figure (median)")
    p.add_argument("--seconds", type=float, default=3.0, help="seconds per throughput run")
    p.add_argument("--latency-requests", type=int, default=300, help="requests per latency run (1 client)")
    p.add_argument("--swaps", type=int, default=20, help="adapter replacements under load")
    p.add_argument("--threads", type=int, default=0, help="server torch threads (0: the server's default)")
    p.add_argument("--max-batch", type=int, default=16, help="the batched server's --max-batch")
    p.add_argument("--only", choices=["all", "latency"], default="all",
                   help="latency: p50/p99 per action only (with FLOPs and the bf16 matmul peak)")
    p.add_argument("--work-dir", help="keep the base, adapters and server logs here")
    p.add_argument("--histogram", metavar="PNG", help="write a histogram of the 1-client latencies to this PNG")
    scale = p.add_argument_group("--scale: one server over a folder of many adapter files (bench/serve_scale.py)")
    scale.add_argument("--scale", action="store_true", help="run the fleet-scale figures instead")
    scale.add_argument("--files", type=int, default=1000, help="adapter files in the folder")
    scale.add_argument("--max-adapters", type=int, default=32, help="the server's resident adapter budget")
    scale.add_argument("--scale-adapter-mb", type=float, default=64.0,
                       help="the server's --max-adapter-mb (resident adapters, and the engine's pool)")
    scale.add_argument("--zipf-adapters", type=int, default=200, help="adapters the Zipf clients draw from")
    scale.add_argument("--sessions", type=int, default=10000, help="distinct sessions before RSS is read")
    from bench.capacity import add_arguments

    add_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.runs < 1 or args.seconds <= 0 or args.swaps < 1:
        print("tail-bench serve: --runs, --seconds and --swaps must be positive", file=sys.stderr)
        return 2
    try:
        preset(args.preset, **parse_overrides(args.set))  # PolicyConfig checks its fields
    except (ValueError, TypeError) as exc:
        print(f"tail-bench serve: --set: {exc}", file=sys.stderr)
        return 2
    if args.scale and (args.files < 300 or args.zipf_adapters > args.files - 200 or args.max_adapters < 1):
        print("tail-bench serve --scale: needs --files >= 300, --zipf-adapters <= files - 200, --max-adapters >= 1",
              file=sys.stderr)
        return 2
    if args.capacity:
        from bench.capacity import check_arguments

        problem = check_arguments(args)
        if problem:
            print(f"tail-bench serve --capacity: {problem}", file=sys.stderr)
            return 2
    try:
        if args.capacity:
            from bench.capacity import run as run_capacity

            result = in_work_dir(args, run_capacity)
        elif args.scale:
            from bench.serve_scale import run as run_scale

            result = in_work_dir(args, run_scale)
        else:
            result = in_work_dir(args, run)
    except (RuntimeError, OSError) as exc:
        print(f"tail-bench serve: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>22}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
