"""tail-bench serve --scale: one tail-serve over a folder of 1,000 adapter files.

One server process (the small preset by default), its folder filled with `--files` adapter
files (80% LoRA, 10% bottleneck, 10% prefix: bench.testkit.make_adapter_files), resident
adapters capped by `--max-adapters` (32). Clients are threads in this process; every
request carries the adapter's own task instruction (from its metadata, what a robot on
that task sends). In order:

- start_to_healthy_s: from starting the process to its first `status: ok` health reply;
  `start_to_healthy_empty_s` the same with an empty folder (Python, torch, the base and
  Zenoh: what the files do not add); `listed`: the adapters its paged listing returns
  (base not counted).
- cold: 4 clients step episodes on warm adapters (a quiet window, then the burst); one
  thread sends first requests to 50 never-used adapters back to back (`cold_p50_ms`,
  `cold_p99_ms`: round trips). `other_p99_ratio`: the 4 clients' p99 during the burst
  over before it.
- zipf: 16 closed-loop clients, each 20-step episode on an adapter drawn from `--zipf-adapters`
  (200) with Zipf s = 1.1, against the same 16 clients all on one adapter, run by run
  interleaved (`zipf_over_single`: median of the per-run throughput ratios), with the
  loads and evictions the Zipf runs caused.
- rss: 10,000 distinct sessions, one request each: the first 1,000 on every adapter in
  the folder (all touched), the rest over 16 adapters; then, 3.5 s on (its heap trimmed
  once: server.process.heap), the server's RSS:
  `rss_over_budget_mb` = RSS after - RSS when healthy (the base and the runtime) - the
  adapter budget (max-adapters x the largest adapter's weights, or --max-adapter-mb if
  smaller). Everything else stays inside the figure: the engine's stacked pool (bounded
  by --max-adapter-mb too), merged q/k/v forms, session frames (the server's
  --max-session-mb, 64 here), the index of every file.
- loads: per phase (`load_phases`: cold, zipf, rss, by when each load was asked for), the
  server's own record of every adapter load (`tail/metrics?loads=N`): how many, the queue
  wait (asked for to started) and the load (started to ended), p50/p99/max in ms;
  `load_slowest`, the 5 loads asked for longest before they ended.

    tail-bench serve --scale --preset small --json
"""
from __future__ import annotations

import argparse
import os
import statistics
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from toolbox.hardware import cpu_model
from toolbox.percentile import percentile
from bench.testkit import ServerProcess, make_adapter_files, make_base, observation
from bench.server_run import rss_mb, wait_serving
from server.store.loader import REQUEST, summarize
from tail_client.client import PolicyClient, PolicyError
from tail_client.protocol import ActRequest
from tail_client.zenoh_config import client_settings, free_port, local_endpoint

INSTRUCTION = "pick up the bowl"      # the task make_adapter_files writes into every file's metadata
SESSION_MB = 64
RSS_SETTLE_S = 3.5    # after the RSS phase's last reply, before its RSS is read
TARGETS = {"start_to_healthy_s": "<= 5", "listed": "== files", "cold_p50_ms": "<= 30", "cold_p99_ms": "<= 100",
           "other_p99_ratio": "<= 2", "zipf_over_single": ">= 0.6", "failed": "== 0", "rss_over_budget_mb": "<= 200"}


def say(msg: str) -> None:
    import sys

    print(f"[serve scale] {msg}", file=sys.stderr, flush=True)


class Clients:
    """Closed-loop client threads sharing one PolicyClient; latencies and failures per phase."""

    def __init__(self, client: PolicyClient, image_size: int, seed: int = 0):
        self.client = client
        rng = np.random.default_rng(seed)
        self.obs = [observation(rng, image_size) for _ in range(16)]
        self.lock = threading.Lock()
        self.failures: list[str] = []

    def step(self, adapter: str, session: str, step: int, replies: list | None = None) -> float | None:
        """One request; -> its round trip in ms, or None (a failure, recorded). The reply is
        appended to `replies` if given (its server-side queue and compute times)."""
        images, state = self.obs[(step + len(session)) % len(self.obs)]
        req = ActRequest(adapter, session, step, images, state, INSTRUCTION, reset=step == 0,
                         client_time_ns=time.time_ns())
        start = time.perf_counter()
        try:
            reply = self.client.act(req, timeout_s=10.0)
        except PolicyError as exc:
            with self.lock:
                self.failures.append(f"{adapter}: {exc}"[:200])
            return None
        if replies is not None:
            replies.append(reply)
        return (time.perf_counter() - start) * 1000

    def loop(self, pick, stop: threading.Event, out: list, episode_steps: int = 20) -> None:
        """Episodes until `stop`, each on adapter pick(); appends (time, ms) per reply to out."""
        while not stop.is_set():
            adapter, session = pick(), uuid.uuid4().hex[:12]
            for step in range(episode_steps):
                if stop.is_set():
                    break
                ms = self.step(adapter, session, step)
                if ms is None:
                    break
                out.append((time.perf_counter(), ms))

    def run(self, picks: list, seconds: float) -> list[tuple[float, float]]:
        out: list = []
        stop = threading.Event()
        threads = [threading.Thread(target=self.loop, args=(p, stop, out), daemon=True) for p in picks]
        for t in threads:
            t.start()
        time.sleep(seconds)
        stop.set()
        for t in threads:
            t.join(timeout=30)
        return out


def start(files: dict, root: Path, args: argparse.Namespace, name: str = "scale") -> tuple[ServerProcess, PolicyClient, float]:
    port = free_port()
    extra = ["--dtype", args.dtype, "--max-adapters", str(args.max_adapters), "--max-session-mb", str(SESSION_MB),
             "--max-adapter-mb", str(args.scale_adapter_mb)]
    if args.threads:
        extra += ["--threads", str(args.threads)]
    t0 = time.perf_counter()
    proc = ServerProcess(files["base"], files["folder"], port, root / f"{name}.log", extra=extra,
                         namespace="benchscale").start()
    client = PolicyClient("benchscale", client_settings([local_endpoint(port)]), timeout_s=30)
    try:
        wait_serving(proc, client)
    except RuntimeError:
        client.close()
        proc.stop()
        raise
    return proc, client, time.perf_counter() - t0


def cold_phase(clients: Clients, ids: list[str], warm: list[str], n_cold: int = 50) -> dict:
    for a in warm:                           # resident and prepared before the quiet window
        clients.step(a, uuid.uuid4().hex[:12], 0)
    others, stop = [], threading.Event()
    threads = [threading.Thread(target=clients.loop, args=(lambda a=a: a, stop, others), daemon=True) for a in warm]
    for t in threads:
        t.start()
    time.sleep(3.0)
    burst_start = time.perf_counter()
    cold_ms, cold_replies, queue = [], [], list(ids[:n_cold])
    lock = threading.Lock()

    def burst() -> None:
        while True:
            with lock:
                if not queue:
                    return
                adapter = queue.pop(0)
            ms = clients.step(adapter, uuid.uuid4().hex[:12], 0, cold_replies)
            if ms is not None:
                with lock:
                    cold_ms.append(ms)

    senders = [threading.Thread(target=burst, daemon=True)]
    for t in senders:
        t.start()
    for t in senders:
        t.join(timeout=120)
    burst_end = time.perf_counter()
    time.sleep(0.2)
    stop.set()
    for t in threads:
        t.join(timeout=30)
    before = [ms for at, ms in others if burst_start - 3.0 + 0.5 <= at < burst_start]
    during = [ms for at, ms in others if burst_start <= at <= burst_end]
    out = {"cold_p50_ms": percentile(cold_ms, 50, 1), "cold_p99_ms": percentile(cold_ms, 99, 1),
           "cold_loads": len(cold_ms), "cold_burst_s": round(burst_end - burst_start, 2),
           "other_p99_before_ms": percentile(before, 99, 1), "other_p99_during_ms": percentile(during, 99, 1),
           "other_p50_before_ms": percentile(before, 50, 1), "other_p50_during_ms": percentile(during, 50, 1),
           # where a cold request's time went, server-side: waiting (its load, then a batch) and its batch
           "cold_queue_p50_ms": percentile([r.queue_ms for r in cold_replies], 50, 1),
           "cold_compute_p50_ms": percentile([r.compute_ms for r in cold_replies], 50, 1),
           "cold_batch_p50": percentile([r.batch_size for r in cold_replies], 50)}
    before_p99, during_p99 = out["other_p99_before_ms"], out["other_p99_during_ms"]
    out["other_p99_ratio"] = round(during_p99 / before_p99, 2) if before_p99 and during_p99 is not None else None
    cold = set(ids[:n_cold])   # the loader thread's part of each (file read to prepared), as the server timed it
    out["cold_load_p50_ms"] = percentile([r["load_ms"] for r in clients.client.all_adapters()
                                          if r["id"] in cold and r.get("load_ms")], 50, 1)
    say(f"cold first requests: p50 {out['cold_p50_ms']} ms, p99 {out['cold_p99_ms']} ms; 4 other clients' p99 "
        f"{out['other_p99_before_ms']} -> {out['other_p99_during_ms']} ms during the burst")
    return out


def zipf_phase(clients: Clients, ids: list[str], runs: int, seconds: float, seed: int = 0) -> dict:
    ranks = np.arange(1, len(ids) + 1)
    weights = 1.0 / ranks ** 1.1
    weights /= weights.sum()
    rng = np.random.default_rng(seed)
    rng_lock = threading.Lock()

    def zipf() -> str:
        with rng_lock:
            return ids[int(rng.choice(len(ids), p=weights))]

    single = [lambda: ids[0]] * 16
    before = clients.client.metrics()["totals"]
    clients.run([zipf] * 16, min(2.0, seconds))          # warm-up
    clients.run(single, min(1.0, seconds))
    rates = {"zipf": [], "single": []}
    for r in range(runs):
        for name, picks in (("zipf", [zipf] * 16), ("single", single)):
            rates[name].append(len(clients.run(picks, seconds)) / seconds)
        say(f"run {r + 1}/{runs}: 16 clients, Zipf over {len(ids)} adapters {rates['zipf'][-1]:.1f} req/s, "
            f"all on one adapter {rates['single'][-1]:.1f} req/s")
    after = clients.client.metrics()["totals"]
    return {"zipf_over_single": round(statistics.median(z / s for z, s in zip(rates["zipf"], rates["single"])), 3),
            "throughput_zipf_16": round(statistics.median(rates["zipf"]), 1),
            "throughput_single_16": round(statistics.median(rates["single"]), 1),
            "zipf_loads": after["loads"] - before["loads"], "zipf_evictions": after["evictions"] - before["evictions"]}


def rss_phase(clients: Clients, ids: list[str], sessions: int, pid: int) -> dict:
    order, lock, start = list(range(sessions)), threading.Lock(), time.perf_counter()

    def worker() -> None:
        while True:
            with lock:
                if not order:
                    return
                i = order.pop()
            clients.step(ids[i] if i < len(ids) else ids[i % 16], f"rss{i}", 0)

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=1800)
    # the server hands freed heap back at most every 2 s, in its 1-s housekeeping tick
    # (server.process.heap): read what it holds once that has had its turn, not what it has just freed
    time.sleep(RSS_SETTLE_S)
    return {"rss_sessions": sessions, "rss_adapters_touched": min(sessions, len(ids)),
            "rss_phase_s": round(time.perf_counter() - start, 1), "rss_after_mb": round(rss_mb(pid), 1),
            "rss_read_after_s": RSS_SETTLE_S}


def load_figures(records: list[dict], marks: list[tuple[str, float]]) -> dict:
    """The server's load records (asked, started, ended: ms of time.monotonic()) summarised per
    phase (`marks`: (phase, when it started), the last one its end), and the slowest five."""
    phases = {}
    for (name, since), (_, until) in zip(marks, marks[1:]):
        rows = [r for r in records if since * 1000 <= r["asked_ms"] < until * 1000]
        phases[name] = summarize(rows, REQUEST)
    requests = [r for r in records if r["lane"] == REQUEST]
    slowest = sorted(requests, key=lambda r: r["ended_ms"] - r["asked_ms"])[-5:][::-1]
    every = summarize(requests, REQUEST)
    say(f"adapter loads: {every['loads']}, queue wait p50 {every['queue_wait_p50_ms']} / max "
        f"{every['queue_wait_max_ms']} ms, load p50 {every['load_p50_ms']} / max {every['load_max_ms']} ms")
    return {"load_phases": phases, "load_queue_wait_max_ms": every["queue_wait_max_ms"],
            "load_max_ms": every["load_max_ms"], "load_records_kept": len(records),
            "load_slowest": [{"id": r["id"], "queue_wait_ms": round(r["started_ms"] - r["asked_ms"], 1),
                              "load_ms": round(r["ended_ms"] - r["started_ms"], 1)} for r in slowest]}


def run(args: argparse.Namespace, root: Path) -> dict:
    """Every figure, with its files under `root` (bench.serve.in_work_dir)."""
    folder = root / "adapters"
    folder.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    say(f"writing a {args.preset} base and {args.files} adapter files under {root}")
    model, fp = make_base(root / "base.safetensors", args.preset)
    ids = make_adapter_files(folder, model, fp, args.files)
    del model
    files = {"base": root / "base.safetensors", "folder": folder}
    result: dict = {"preset": args.preset, "dtype": args.dtype, "files": args.files, "max_adapters": args.max_adapters,
                    "max_adapter_mb": args.scale_adapter_mb,
                    "max_session_mb": SESSION_MB, "cpu_count": os.cpu_count(), "cpu": cpu_model(),
                    "load_avg_before": round(os.getloadavg()[0], 2), "files_written_s": round(time.perf_counter() - t0, 1)}
    empty = root / "empty"
    empty.mkdir(exist_ok=True)
    proc, client, result["start_to_healthy_empty_s"] = start({"base": files["base"], "folder": empty}, root, args,
                                                             "empty")
    client.close()
    proc.stop()
    result["start_to_healthy_empty_s"] = round(result["start_to_healthy_empty_s"], 2)
    proc, client, healthy_s = start(files, root, args)
    try:
        result["start_to_healthy_s"] = round(healthy_s, 2)
        result["rss_healthy_mb"] = round(rss_mb(proc.proc.pid), 1)
        rows = client.all_adapters()
        result["listed"] = sum(1 for r in rows if r["id"] != "base")
        say(f"healthy {healthy_s:.2f} s after start, {result['listed']} adapters listed")
        clients = Clients(client, client.health()["image_size"])
        marks = [("cold", time.monotonic())]         # the server's load records use the same clock
        result.update(cold_phase(clients, ids[100:], ids[:4]))
        result["pool_builds_after_cold"] = client.health().get("pool_builds")
        zipf_ids = ids[200:200 + args.zipf_adapters]
        marks.append(("zipf", time.monotonic()))
        result.update(zipf_phase(clients, zipf_ids, args.runs, args.seconds))
        say(f"zipf over single: {result['zipf_over_single']} ({result['zipf_loads']} loads, "
            f"{result['zipf_evictions']} evictions)")
        marks.append(("rss", time.monotonic()))
        result.update(rss_phase(clients, ids, args.sessions, proc.proc.pid))
        marks.append(("end", time.monotonic()))
        result.update(load_figures(client.metrics(loads=4096).get("load_records", []), marks))
        widest = max(r.get("weight_bytes") or 0 for r in client.all_adapters())
        budget_mb = min(args.max_adapters * widest / 2**20, args.scale_adapter_mb)
        result["adapter_budget_mb"] = round(budget_mb, 1)
        result["rss_over_budget_mb"] = round(result["rss_after_mb"] - result["rss_healthy_mb"] - budget_mb, 1)
        totals = client.metrics()["totals"]
        result["loads"], result["evictions"] = totals["loads"], totals["evictions"]
        health = client.health()
        result["rss_parts_mb"] = {"adapters": health["adapter_mb"], "engine_pool": health["engine_pool_mb"],
                                  "engine_merged": health["engine_merged_mb"], "sessions": health["session_mb"]}
        result["heap_trims"], result["heap_trim_ms"] = health.get("heap_trims"), health.get("heap_trim_ms")
        # pool rebuilds (in line or on the build thread) and the rows run apart while one was due
        result["pool_builds"], result["rows_apart"] = health.get("pool_builds"), health.get("rows_apart")
        # step graphs (server/engine/step_graph.py): batches of one session; each trace is kept for the process's life
        result["graph_builds"], result["graph_traces"] = health.get("graph_builds"), health.get("graph_traces")
        result["sessions_kept"] = health["sessions"]
        result["session_mb"] = health["session_mb"]
        result["failed"] = len(clients.failures)
        if clients.failures:
            result["failures"] = clients.failures[:3]
        say(f"RSS {result['rss_healthy_mb']} MB healthy -> {result['rss_after_mb']} MB after {args.sessions} "
            f"sessions; over base + budget: {result['rss_over_budget_mb']} MB")
    finally:
        client.close()
        proc.stop()
    result["load_avg_after"] = round(os.getloadavg()[0], 2)
    result["targets"] = TARGETS
    return result
