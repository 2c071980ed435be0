"""tail-bench serve --capacity: how many robots, each stepping at its control rate, one tail-serve holds.

Each robot is an open-loop session: it sends step k of its episode at phase + k / rate
(plus jitter), whether or not step k-1 has been answered, as a control loop does, so a slow
server shows up as latency and late replies, not as fewer requests (no coordinated
omission). Robots have their own phase, their own episodes (their own frame sequence and
state, step numbers from 0, a new session per episode) and an adapter per episode drawn
from `--adapters` files with Zipf popularity (s = --zipf), the fleet bench's mix of kinds
(bench.testkit.make_adapter_files: 80% LoRA, 10% bottleneck, 10% prefix).

The load generator is one thread of this process: payloads are assembled from frames
encoded once (tail_client/protocol.py's layout, checked byte for byte against `encode`), sent
as asynchronous Zenoh queries whose replies arrive on Zenoh's callback. Latency is from
when the step was due (not when it went out) to its reply. Per robot count N: achieved
replies/s, p50/p99/max, late replies (later than one period), failed (error replies and
timeouts), server and generator CPU per reply (/proc), and how late the generator sent.

N doubles from --start-robots until a level fails, then is bisected between the last
level that held and the first that did not. A level holds when p99 <= 50 ms, 0 failed and
>= 99% of steps are answered within one period; `robots_at_rate` is the largest N that
held. `robots_per_server_core` = 1 / (server CPU s per reply x rate): the robots one fully
busy core carries at that level's cost per reply.

    tail-bench serve --capacity --preset small --json
    tail-bench serve --capacity --rate 20 --adapters 30 --start-robots 4 --plot capacity.png
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.server_run import pct, process_cpu_s, start_server
from toolbox.hardware import cpu_model
from tail_client.protocol import (MAGIC, PROTOCOL_VERSION, ActReply, ActRequest, ErrorReply, ProtocolError, decode,
                                  encode)
from bench.testkit import make_adapter_files, make_base, observation

P99_MS, ON_TIME = 50.0, 0.99          # what a level must hold
INSTRUCTION = "pick up the bowl"      # the task make_adapter_files writes into every file
FRAMES = 16                           # distinct observations (encoded once each)
_PREFIX = struct.Struct("<4sHI")


def say(msg: str) -> None:
    print(f"[serve capacity] {msg}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Step:
    """One request of the schedule: when it is due (s from the level's start) and what it carries."""
    at: float
    robot: int
    session: str
    step: int
    adapter: str
    frame: int


def zipf_weights(n: int, s: float) -> np.ndarray:
    w = 1.0 / np.arange(1, n + 1) ** s
    return w / w.sum()


def schedule(robots: int, rate: float, seconds: float, adapters: list[str], seed: int = 0, jitter: float = 0.1,
             episode_steps: int = 100, zipf: float = 1.1, tag: str = "") -> list[Step]:
    """Every step N robots send in `seconds`, in time order. Robot r's step k is due at
    phase_r + (k + jitter/2 + u) / rate, phase_r uniform in one period, u uniform in
    +-jitter/2 (so a robot's steps stay in order for jitter < 1). Each episode lasts 0.5-1.5x episode_steps
    steps on one adapter drawn with Zipf(zipf) popularity; then a new session starts at step 0."""
    rng = np.random.default_rng(seed)
    period, weights = 1.0 / rate, zipf_weights(len(adapters), zipf)
    out: list[Step] = []
    for r in range(robots):
        phase, k, episode = rng.uniform(0, period), 0, 0
        offset = int(rng.integers(FRAMES))               # its own frame sequence
        while True:
            length = max(1, int(round(episode_steps * rng.uniform(0.5, 1.5))))
            adapter = adapters[int(rng.choice(len(adapters), p=weights))]
            session = f"{tag}r{r}e{episode}"
            for step in range(length):
                at = phase + (k + jitter / 2 + rng.uniform(-jitter / 2, jitter / 2)) * period   # never < 0
                if at >= seconds:
                    break
                out.append(Step(at, r, session, step, adapter, (offset + 3 * k) % FRAMES))
                k += 1
            else:
                episode += 1
                continue
            break
    out.sort(key=lambda s: (s.at, s.robot))
    return out


class Payloads:
    """act_request bytes from frames encoded once: only the small JSON header is made per request."""

    def __init__(self, image_size: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.blobs, self.specs = [], None
        for _ in range(FRAMES):
            images, state = observation(rng, image_size)
            full = encode(ActRequest("a", "s", 0, images, state, INSTRUCTION))
            n = _PREFIX.unpack_from(full)[2]
            self.specs = json.loads(full[_PREFIX.size:_PREFIX.size + n])["arrays"]
            self.blobs.append(full[_PREFIX.size + n:])

    def request(self, s: Step, client_time_ns: int = 0) -> bytes:
        fields = {"adapter_id": s.adapter, "session_id": s.session, "step": s.step, "reset": s.step == 0,
                  "instruction": INSTRUCTION, "client_time_ns": client_time_ns}
        header = json.dumps({"type": "act_request", "fields": fields, "arrays": self.specs},
                            separators=(",", ":")).encode()
        return b"".join((_PREFIX.pack(MAGIC, PROTOCOL_VERSION, len(header)), header, self.blobs[s.frame]))


def _num(x: float, digits: int = 2) -> float | None:
    return None if x != x else round(x, digits)      # NaN (no replies) is null in the JSON


def pace(steps: list[Step], t0: float, send, clock=time.perf_counter, sleep=time.sleep, warmup_s: float = 0.0,
         window_starts=None) -> None:
    """Call send(i, step, due, now) for each step once clock() reaches t0 + step.at (a late
    one at once: open loop, nothing waits for replies); window_starts() just before the
    first step due at or after warmup_s."""
    for i, s in enumerate(steps):
        if window_starts is not None and s.at >= warmup_s:
            window_starts()
            window_starts = None
        wait = t0 + s.at - clock()
        if wait > 0:
            sleep(wait)
        send(i, s, t0 + s.at, clock())


def run_level(client, replica: str, payloads: Payloads, steps: list[Step], warmup_s: float, rate: float,
              timeout_s: float, server_pid: int) -> dict:
    """Send `steps` on schedule, asynchronously; -> the level's figures (steps due before
    warmup_s are sent but not counted)."""
    import zenoh

    key, n = client.keys.replica(replica, "act"), len(steps)
    due, sent = [0.0] * n, [0.0] * n
    done: list[float | None] = [None] * n
    codes: list[str | None] = [None] * n
    closed = [False] * n

    def handlers(i: int):
        def on_reply(reply) -> None:
            t = time.perf_counter()
            if reply.ok is None:
                codes[i] = "zenoh_error"
                return
            try:
                msg = decode(reply.ok.payload.to_bytes(), (ActReply, ErrorReply))
            except ProtocolError:
                codes[i] = "bad_reply"
                return
            if isinstance(msg, ErrorReply):
                codes[i] = msg.code
            else:
                done[i] = t

        def on_drop() -> None:
            closed[i] = True
        return zenoh.handlers.Callback(on_reply, on_drop)

    cpu0: dict = {}

    def window_starts() -> None:
        cpu0.update(gen=process_cpu_s(), server=process_cpu_s(server_pid), wall=time.perf_counter())

    def send(i: int, s: Step, due_at: float, now: float) -> None:
        due[i], sent[i] = due_at, now
        client.session.get(key, handlers(i), payload=payloads.request(s, time.time_ns()),
                           encoding="application/octet-stream", timeout=timeout_s)

    t0 = time.perf_counter() + 0.05
    end = t0 + (steps[-1].at if steps else 0.0)
    pace(steps, t0, send, warmup_s=warmup_s, window_starts=window_starts)
    deadline = time.perf_counter() + timeout_s + 2.0      # every query answered or timed out
    while not all(closed) and time.perf_counter() < deadline:
        time.sleep(0.01)
    cpu1 = {"gen": process_cpu_s(), "server": process_cpu_s(server_pid), "wall": time.perf_counter()}
    counted = [i for i, s in enumerate(steps) if s.at >= warmup_s]
    first = t0 + warmup_s
    last = max([done[i] for i in counted if done[i] is not None], default=end)
    lat = [(done[i] - due[i]) * 1000 for i in counted if done[i] is not None]
    failed = sum(1 for i in counted if done[i] is None)
    period_ms = 1000.0 / rate
    on_time = sum(1 for v in lat if v <= period_ms)
    window = (steps[-1].at - warmup_s) if counted else 0.0
    replies = len(lat)
    cpu0 = cpu0 or cpu1
    # achieved: replies over the time they took to come back (a backlog stretches it)
    out = {"asked_per_s": round(len(counted) / window, 1) if window > 0 else 0.0,
           "achieved_per_s": round(replies / max(window, last - first), 1) if window > 0 else 0.0,
           "steps": len(counted), "replies": replies, "failed": failed,
           "p50_ms": _num(pct(lat, 0.5)), "p99_ms": _num(pct(lat, 0.99)), "max_ms": _num(max(lat, default=float("nan"))),
           "late": replies - on_time, "on_time": round(on_time / max(1, len(counted)), 4),
           "send_lag_p99_ms": _num(pct([(sent[i] - due[i]) * 1000 for i in counted], 0.99)),
           "server_cpu_ms_per_reply": round(1000 * (cpu1["server"] - cpu0["server"]) / max(1, replies), 3),
           "generator_cpu_ms_per_request": round(1000 * (cpu1["gen"] - cpu0["gen"]) / max(1, len(counted)), 3),
           "server_cores_busy": round((cpu1["server"] - cpu0["server"]) / max(1e-9, cpu1["wall"] - cpu0["wall"]), 2)}
    errors = sorted({codes[i] for i in counted if codes[i]})
    if errors:
        out["error_codes"] = errors
    out["held"] = bool(failed == 0 and lat and out["p99_ms"] <= P99_MS and out["on_time"] >= ON_TIME)
    return out


def robot_counts(start: int, maximum: int, held, max_levels: int, resolution: float = 0.1):
    """Doubling from `start` until held(n) is False (or `maximum`), then bisection to within
    `resolution` of the boundary; at most `max_levels` calls. -> (largest n that held, capped)."""
    best, bad, n, levels = 0, None, max(1, start), 0
    while levels < max_levels:
        levels += 1
        if held(n):
            best = n
            if n >= maximum:
                return best, True
            if bad is None:
                n = min(maximum, n * 2)
                continue
        else:
            bad = n
        if bad - best <= max(1, int(resolution * best)):
            break
        n = (best + bad) // 2 if best else max(1, bad // 2)
        if n == bad or n == best:
            break
    return best, False


def run(args: argparse.Namespace, root: Path) -> dict:
    """Every figure, with its files under `root` (bench.serve.in_work_dir)."""
    folder = root / "adapters"
    folder.mkdir(exist_ok=True)
    say(f"writing a {args.preset} base and {args.adapters} adapter files under {root}")
    model, fp = make_base(root / "base.safetensors", args.preset)
    ids = make_adapter_files(folder, model, fp, args.adapters)
    del model
    files = {"base": root / "base.safetensors", "folder": folder}
    proc, client = start_server(files, root, "capacity", args, ["--max-batch", str(args.max_batch)])
    result: dict = {"benchmark": "serve_capacity", "preset": args.preset, "dtype": args.dtype, "rate_hz": args.rate,
                    "period_ms": round(1000 / args.rate, 2), "adapters": args.adapters, "zipf_s": args.zipf,
                    "jitter": args.jitter, "episode_steps": args.episode_steps, "level_seconds": args.level_seconds,
                    "warmup_seconds": args.warmup_seconds, "max_batch": args.max_batch,
                    "rule": {"p99_ms": f"<= {P99_MS}", "failed": "== 0", "on_time": f">= {ON_TIME}"},
                    "cpu_count": os.cpu_count(), "cpu": cpu_model(), "load_avg_before": round(os.getloadavg()[0], 2)}
    levels: dict[int, dict] = {}
    started, out_of_time = time.perf_counter(), []
    try:
        replica = client.replicas()[0]
        payloads = Payloads(client.health()["image_size"], args.seed)

        def held(n: int) -> bool:
            if time.perf_counter() - started > args.max_seconds:
                say(f"{args.max_seconds:.0f} s spent: no more levels")
                out_of_time.append(n)
                return False
            steps = schedule(n, args.rate, args.warmup_seconds + args.level_seconds, ids, seed=args.seed + n,
                             jitter=args.jitter, episode_steps=args.episode_steps, zipf=args.zipf, tag=f"n{n}")
            row = run_level(client, replica, payloads, steps, args.warmup_seconds, args.rate, args.timeout_s,
                            proc.proc.pid)
            levels[n] = row
            say(f"{n} robots at {args.rate:g} Hz: {row['achieved_per_s']}/{row['asked_per_s']} replies/s, p50 "
                f"{row['p50_ms']} p99 {row['p99_ms']} max {row['max_ms']} ms, {row['late']} late, {row['failed']} "
                f"failed, server {row['server_cpu_ms_per_reply']} ms CPU/reply: {'held' if row['held'] else 'broke'}")
            time.sleep(1.0)                          # the last level's stragglers are out of the way
            return row["held"]

        if args.robots:
            for n in args.robots:
                held(n)
            best, capped = max([n for n, r in levels.items() if r["held"]], default=0), False
        else:
            best, capped = robot_counts(args.start_robots, args.max_robots, held, args.max_levels)
        health = client.health()
        result["pool_builds"], result["graph_steps"] = health.get("pool_builds"), health.get("graph_steps")
        totals = client.metrics()["totals"]
        result["loads"], result["evictions"] = totals["loads"], totals["evictions"]
    finally:
        client.close()
        proc.stop()
    result["levels"] = {str(n): levels[n] for n in sorted(levels)}
    result["robots_at_rate"], result["capped_at_max_robots"] = best, capped
    result["stopped_by_max_seconds"] = bool(out_of_time)       # the search ended early: a lower bound
    at = levels.get(best)
    if at:
        cost = at["server_cpu_ms_per_reply"] / 1000
        result["server_cpu_ms_per_reply"] = at["server_cpu_ms_per_reply"]
        result["generator_cpu_ms_per_request"] = at["generator_cpu_ms_per_request"]
        result["robots_per_server_core"] = round(1 / (cost * args.rate), 1) if cost > 0 else None
    result["load_avg_after"] = round(os.getloadavg()[0], 2)
    if args.plot and levels:
        from bench.plots import capacity_plot

        capacity_plot(args.plot, result)
        result["plot"] = str(args.plot)
    say(f"robots_at_rate: {best}{' (capped)' if capped else ''} at {args.rate:g} Hz")
    return result


def _counts(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"robot counts are integers separated by commas, got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("--capacity: robots at a control rate, open loop (bench/capacity.py)")
    g.add_argument("--capacity", action="store_true", help="run the capacity figures instead")
    g.add_argument("--rate", type=float, default=10.0, help="each robot's control rate in Hz")
    g.add_argument("--adapters", type=int, default=100, help="adapter files (mixed kinds) the robots draw from")
    g.add_argument("--zipf", type=float, default=1.1, help="Zipf exponent of adapter popularity")
    g.add_argument("--jitter", type=float, default=0.1, help="send-time jitter, a fraction of a period")
    g.add_argument("--episode-steps", type=int, default=100, help="mean steps per episode")
    g.add_argument("--robots", type=_counts, default=None,
                   metavar="N,N,...", help="these robot counts only (default: double from --start-robots, bisect)")
    g.add_argument("--start-robots", type=int, default=8, help="first robot count of the search")
    g.add_argument("--max-robots", type=int, default=512, help="largest robot count tried")
    g.add_argument("--max-levels", type=int, default=12, help="robot counts tried at most")
    g.add_argument("--level-seconds", type=float, default=8.0, help="measured seconds per robot count")
    g.add_argument("--warmup-seconds", type=float, default=2.0, help="uncounted seconds before each")
    g.add_argument("--timeout-s", type=float, default=5.0, help="a request unanswered this long has failed")
    g.add_argument("--max-seconds", type=float, default=600.0, help="no new robot count after this long")
    g.add_argument("--seed", type=int, default=0, help="schedule and frames seed")
    g.add_argument("--plot", metavar="PNG", help="write p99 against robot count to this PNG")


def check_arguments(args: argparse.Namespace) -> str | None:
    """-> one line saying what is wrong, or None."""
    if not (0 < args.rate <= 1000) or args.adapters < 1 or args.episode_steps < 1 or not (0 <= args.jitter < 1):
        return "--rate must be in (0, 1000], --adapters and --episode-steps >= 1, --jitter in [0, 1)"
    if args.start_robots < 1 or args.max_robots < args.start_robots or args.max_levels < 1:
        return "--start-robots must be >= 1, --max-robots >= --start-robots, --max-levels >= 1"
    if args.robots is not None and (not args.robots or min(args.robots) < 1 or max(args.robots) > 4096):
        return "--robots takes robot counts from 1 to 4096, e.g. 4,8,16"
    if args.level_seconds <= 0 or args.warmup_seconds < 0 or args.timeout_s <= 0 or args.max_seconds <= 0:
        return "--level-seconds, --timeout-s and --max-seconds must be positive, --warmup-seconds >= 0"
    return None
