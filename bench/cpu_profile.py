"""tail-bench cpu-profile: where one reply's server CPU goes, at a fixed number of open-loop robots.

The robots are tail-bench serve --capacity's (bench/capacity.py: the same schedule, payloads
and asynchronous load generator, the same adapter files of mixed kinds with Zipf
popularity). tail-serve runs under a sampling launcher (`python -m bench.cpu_profile _serve
... -- <tail-serve arguments>`) that runs server.process.cli unchanged and adds one thread: every
--interval-ms it reads the main thread's CPU clock (the batcher loop: intake, decode,
validation, batch formation, the forward, encode and replies all run there) and that
thread's Python stack, and books the CPU used since the last sample to that stack. The
thread sleeps until the measured window begins (SIGUSR1) and writes the stacks when it
ends (SIGUSR2). The other threads (Zenoh's runtime, the adapter loaders, the pool builder)
are measured per thread from /proc/<pid>/task. One level runs first with the sampler off,
so the JSON says what the sampler itself costs.

A sample's category is that of the innermost frame a rule names (bench/cpu_profile.py,
RULES; a frame in WHOLE names its whole subtree), with frames of tail_client/protocol.py inside it making it decode or encode, and an
innermost line of server code that copies or stacks arrays making it copies. Per category:
ms of main-thread CPU per reply. `--stacks-out` writes the collapsed stacks (flame-graph
input, `file:function;...;file:function:line seconds`).

    tail-bench cpu-profile --robots 8 --seconds 20 --json
    tail-bench cpu-profile --robots 4 --seconds 5 --adapters 10 --out cpu.json --stacks-out stacks.txt
"""
from __future__ import annotations

import json
import linecache
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

from toolbox import command_line

ROOT = Path(__file__).resolve().parent.parent

# (file, function or "*", category); the innermost frame that one names decides the sample
RULES = [
    ("server/scheduling/batcher.py", "_next", "intake: polling the channels"),
    ("server/scheduling/batcher.py", "poll", "intake: polling the channels"),
    ("server/scheduling/batcher.py", "_take_in", "intake: polling the channels"),
    ("server/scheduling/batcher.py", "_await_load", "intake: polling the channels"),
    ("server/scheduling/batcher.py", "submit", "intake: per request (payload bytes, arrivals, prefetch)"),
    ("server/scheduling/arrivals.py", "*", "batch formation"),
    ("server/scheduling/batcher.py", "_collect", "batch formation"),
    ("server/scheduling/batcher.py", "_process", "batch formation"),
    ("server/scheduling/batcher.py", "serve", "batch formation"),
    ("server/scheduling/batcher.py", "_expire_waiting", "batch formation"),
    ("server/scheduling/waiting.py", "*", "batch formation"),
    ("server/scheduling/batcher.py", "_validate", "validation (session check, history, adapter lookup)"),
    ("server/wire/sessions.py", "check", "validation (session check, history, adapter lookup)"),
    ("server/wire/sessions.py", "history", "validation (session check, history, adapter lookup)"),
    ("server/store/store.py", "*", "validation (session check, history, adapter lookup)"),
    ("server/store/residency.py", "*", "validation (session check, history, adapter lookup)"),
    ("server/scheduling/batcher.py", "_encode_reply", "encode reply"),
    ("server/scheduling/batcher.py", "_reply", "send reply (Zenoh)"),
    ("server/scheduling/batcher.py", "_reply_error", "send reply (Zenoh)"),
    ("server/scheduling/batcher.py", "_compute", "after the forward (session commit, metrics, stats)"),
    ("server/scheduling/batcher.py", "_count", "after the forward (session commit, metrics, stats)"),
    ("server/wire/sessions.py", "commit", "after the forward (session commit, metrics, stats)"),
    ("server/wire/metrics.py", "*", "after the forward (session commit, metrics, stats)"),
    ("server/engine/patch_embedding.py", "*", "forward: patch embedding (uint8 frames in)"),
    ("server/engine/step_graph.py", "*", "forward: step graph"),
    ("server/engine/engine.py", "_by_graph", "forward: step graph"),
    ("server/engine/engine.py", "task_embeddings", "forward: task embedding (cached)"),
    ("server/engine/engine.py", "_step_tokens", "forward: model (vision, fusion, decoder, head)"),
    ("server/engine/engine.py", "_actions", "forward: model (vision, fusion, decoder, head)"),
    ("server/engine/engine.py", "steady_step", "forward: model (vision, fusion, decoder, head)"),
    ("policy/", "*", "forward: model (vision, fusion, decoder, head)"),
    ("adapters/", "*", "forward: model (vision, fusion, decoder, head)"),
    ("server/engine/adapter_forms.py", "*", "forward: adapter weights per batch (pool, row views)"),
    ("server/engine/pool_build.py", "*", "forward: adapter weights per batch (pool, row views)"),
    ("server/engine/engine.py", "*", "forward: engine glue (rows, windows, tensors)"),
    ("server/scheduling/isolation.py", "*", "forward: engine glue (rows, windows, tensors)"),
    ("server/process/app.py", "*", "housekeeping (health, metrics replies, summary)"),
    ("server/wire/sessions.py", "*", "housekeeping (health, metrics replies, summary)"),
]
# a frame that names its whole subtree, whatever the frames inside it are
WHOLE = [("server/engine/engine.py", "<lambda>", "forward: patch embedding (uint8 frames in)")]   # Engine._patch_embed
COPIES = "copies (request arrays, frames stacked into batch tensors)"
COPY_MARKS = (".copy(", "np.stack(", "torch.from_numpy(")


_SHORT: dict[str, str] = {}


def _short(path: str) -> str:
    """A code file's path as the stacks name it: from the repository or site-packages (cached)."""
    name = _SHORT.get(path)
    if name is None:
        if "site-packages/" in path:
            name = path.split("site-packages/", 1)[1]
        else:
            try:
                name = str(Path(path).resolve().relative_to(ROOT))
            except ValueError:
                name = Path(path).name
        _SHORT[path] = name
    return name


# ---------------------------------------------------------------- inside tail-serve
class Sampler(threading.Thread):
    """Books the CPU the `target` thread used between samples to its Python stack at the sample."""

    def __init__(self, target: int, interval_s: float, out: Path):
        super().__init__(name="cpu-sampler", daemon=True)
        self.target, self.interval_s, self.out = target, interval_s, out
        self.on, self.done = threading.Event(), threading.Event()
        self.stacks: dict[str, float] = {}

    def key(self, frame) -> str:
        parts, depth = [], 0
        while frame is not None and depth < 80:
            code = frame.f_code
            name = f"{_short(code.co_filename)}:{code.co_name}"
            parts.append(f"{name}:{frame.f_lineno}" if not parts else name)
            frame, depth = frame.f_back, depth + 1
        return ";".join(reversed(parts)) or "(no Python frame)"

    def run(self) -> None:
        clock = time.pthread_getcpuclockid(self.target)
        self.on.wait()
        cpu0 = last = time.clock_gettime(clock)
        wall0, samples = time.perf_counter(), 0
        while not self.done.is_set():
            time.sleep(self.interval_s)
            now = time.clock_gettime(clock)
            key = self.key(sys._current_frames().get(self.target))
            self.stacks[key] = self.stacks.get(key, 0.0) + (now - last)
            last, samples = now, samples + 1
        record = {"cpu_s": last - cpu0, "wall_s": time.perf_counter() - wall0, "samples": samples,
                  "interval_s": self.interval_s, "sampler_tid": threading.get_native_id(), "stacks": self.stacks}
        tmp = self.out.with_name(self.out.name + ".tmp")
        tmp.write_text(json.dumps(record))
        tmp.rename(self.out)


def serve_sampled(argv: list[str]) -> int:
    """`_serve --stacks PATH --interval-ms MS -- <tail-serve arguments>`: server.process.cli.main with a Sampler."""
    cut = argv.index("--")
    opts = dict(zip(argv[:cut:2], argv[1:cut:2]))
    sampler = Sampler(threading.main_thread().ident, float(opts["--interval-ms"]) / 1000, Path(opts["--stacks"]))
    sampler.start()
    signal.signal(signal.SIGUSR1, lambda *_: sampler.on.set())
    signal.signal(signal.SIGUSR2, lambda *_: (sampler.done.set(), sampler.on.set()))
    from server.process.cli import main as serve_main

    return serve_main(argv[cut + 1:])


# ---------------------------------------------------------------- the breakdown
def categorize(stack: str) -> str:
    """The category of one collapsed stack (root first, innermost last, `file:function:line`)."""
    frames = stack.split(";")
    inner = frames[-1].rsplit(":", 1)
    innermost_file = inner[0].split(":", 1)[0]
    if innermost_file.startswith(("server/", "tail_client/")) and len(inner) == 2 and inner[1].isdigit():
        line = linecache.getline(str(ROOT / innermost_file), int(inner[1]))
        if any(mark in line for mark in COPY_MARKS):
            return COPIES
    for frame in frames:
        path, _, func = frame.partition(":")
        for where, name, category in WHOLE:
            if path == where and func.split(":", 1)[0] == name:
                return category
    protocol = None
    for frame in reversed(frames):
        path, _, func = frame.partition(":")
        func = func.split(":", 1)[0]
        if path == "tail_client/protocol.py":
            protocol = func                        # the outermost protocol frame so far: decode or encode
            continue
        for where, name, category in RULES:
            if (path == where or (where.endswith("/") and path.startswith(where))) and name in ("*", func):
                if protocol is not None:
                    return "decode request" if protocol.startswith("decode") else "encode reply"
                return category
    return "other (interpreter, libraries outside the serving loop)"


def breakdown(stacks: dict[str, float], replies: int) -> dict[str, float]:
    """ms of CPU per reply per category, largest first."""
    totals: dict[str, float] = {}
    for stack, seconds in stacks.items():
        cat = categorize(stack)
        totals[cat] = totals.get(cat, 0.0) + seconds
    per = {c: round(1000 * s / max(1, replies), 3) for c, s in totals.items()}
    return dict(sorted(per.items(), key=lambda kv: -kv[1]))


def top_lines(stacks: dict[str, float], replies: int, n: int = 15) -> list[dict]:
    """The innermost lines that cost the most, ms per reply."""
    lines: dict[str, float] = {}
    for stack, seconds in stacks.items():
        inner = stack.split(";")[-1]
        lines[inner] = lines.get(inner, 0.0) + seconds
    rows = sorted(lines.items(), key=lambda kv: -kv[1])[:n]
    return [{"where": k, "ms_per_reply": round(1000 * s / max(1, replies), 3)} for k, s in rows]


def thread_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """tid -> (name, CPU seconds) for every thread of `pid` (/proc/<pid>/task)."""
    out, tick = {}, os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except OSError:
            continue
        name = text[text.index("(") + 1:text.rindex(")")]
        fields = text.rsplit(")", 1)[1].split()
        out[int(task.name)] = (name, (int(fields[11]) + int(fields[12])) / tick)
    return out


def per_thread(before: dict, after: dict, pid: int, sampler_tid: int | None, replies: int) -> dict[str, float]:
    """ms of CPU per reply by thread name (the main thread and the sampler named as such)."""
    groups: dict[str, float] = {}
    for tid, (name, cpu) in after.items():
        label = ("main (batcher loop)" if tid == pid else "sampler (the profiler itself)" if tid == sampler_tid
                 else name)
        groups[label] = groups.get(label, 0.0) + cpu - before.get(tid, (name, 0.0))[1]
    # /proc counts in clock ticks (10 ms): a short run's sampler may show none, and its row stays at 0
    named = ("main (batcher loop)", "sampler (the profiler itself)")
    per = {k: round(1000 * v / max(1, replies), 3) for k, v in groups.items() if v > 0 or k in named}
    return dict(sorted(per.items(), key=lambda kv: -kv[1]))


# ---------------------------------------------------------------- the run
def run(args, root: Path) -> dict:
    from bench.capacity import Payloads, run_level, schedule
    from bench.server_run import wait_serving
    from bench.testkit import ServerProcess, make_adapter_files, make_base
    from tail_client.client import PolicyClient
    from tail_client.zenoh_config import client_settings, free_port, local_endpoint

    folder = root / "adapters"
    folder.mkdir(exist_ok=True)
    model, fp = make_base(root / "base.safetensors", args.preset)
    ids = make_adapter_files(folder, model, fp, args.adapters)
    del model
    stacks_path, port = root / "stacks.json", free_port()
    extra = ["--dtype", args.dtype, "--preload", "--max-batch", str(args.max_batch)]
    if args.threads:
        extra += ["--threads", str(args.threads)]
    proc = ServerProcess(root / "base.safetensors", folder, port, root / "server.log", extra=extra,
                         namespace="benchprofile")
    at = proc.args.index("server.process.cli")
    proc.args[at - 1:at + 1] = ["-m", "bench.cpu_profile", "_serve", "--stacks", str(stacks_path),
                                "--interval-ms", str(args.interval_ms), "--"]
    proc.start()
    client = PolicyClient("benchprofile", client_settings([local_endpoint(port)]), timeout_s=30)
    pid = proc.proc.pid
    try:
        wait_serving(proc, client)
        replica = client.replicas()[0]
        payloads = Payloads(client.health()["image_size"], args.seed)
        level = lambda tag, warmup: schedule(args.robots, args.rate, warmup + args.seconds, ids,  # noqa: E731
                                             seed=args.seed + len(tag), tag=tag)
        plain = run_level(client, replica, payloads, level("plain", args.warmup_seconds), args.warmup_seconds,
                          args.rate, 5.0, pid)
        time.sleep(1.0)
        steps = level("sampled", 0.0)
        before = thread_cpu(pid)
        os.kill(pid, signal.SIGUSR1)
        sampled = run_level(client, replica, payloads, steps, 0.0, args.rate, 5.0, pid)
        os.kill(pid, signal.SIGUSR2)
        after = thread_cpu(pid)
        deadline = time.perf_counter() + 10
        while not stacks_path.exists() and time.perf_counter() < deadline:
            time.sleep(0.05)
        health = client.health()
    finally:
        client.close()
        proc.stop()
    record = json.loads(stacks_path.read_text())
    replies = sampled["replies"]
    result = {"benchmark": "serve_cpu_profile", "preset": args.preset, "dtype": args.dtype, "robots": args.robots,
              "rate_hz": args.rate, "adapters": args.adapters, "seconds": args.seconds,
              "interval_ms": args.interval_ms, "cpu_count": os.cpu_count(),
              "load_avg": round(os.getloadavg()[0], 2),
              "plain": _level(plain), "sampled": _level(sampled),
              "mean_batch": health.get("mean_batch"), "graph_steps": health.get("graph_steps"),
              "threads_ms_per_reply": per_thread(before, after, pid, record["sampler_tid"], replies),
              "main_thread": {"sampled_cpu_ms_per_reply": round(1000 * record["cpu_s"] / max(1, replies), 3),
                              "busy_share": round(record["cpu_s"] / max(1e-9, record["wall_s"]), 3),
                              "samples": record["samples"],
                              "categories_ms_per_reply": breakdown(record["stacks"], replies),
                              "top_lines": top_lines(record["stacks"], replies)}}
    if args.stacks_out:
        Path(args.stacks_out).write_text("".join(f"{k} {v:.6f}\n" for k, v in sorted(record["stacks"].items())))
    return result


def _level(row: dict) -> dict:
    keep = ("steps", "replies", "failed", "error_codes", "p50_ms", "p99_ms", "server_cpu_ms_per_reply",
            "generator_cpu_ms_per_request")
    return {k: row[k] for k in keep if k in row}


def build_parser():
    from policy.config import PRESETS

    p = command_line.parser("tail-bench cpu-profile", __doc__)
    p.add_argument("--robots", type=int, default=8, help="open-loop robots, each at --rate Hz")
    p.add_argument("--rate", type=float, default=10.0, help="each robot's control rate in Hz")
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds per level (plain, then sampled)")
    p.add_argument("--warmup-seconds", type=float, default=3.0, help="uncounted seconds before the plain level")
    p.add_argument("--adapters", type=int, default=100, help="adapter files (mixed kinds, Zipf popularity)")
    p.add_argument("--preset", default="small", choices=sorted(PRESETS), help="base preset")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="tail-serve --dtype")
    p.add_argument("--threads", type=int, default=0, help="tail-serve --threads (0: its default)")
    p.add_argument("--max-batch", type=int, default=16, help="tail-serve --max-batch")
    p.add_argument("--interval-ms", type=float, default=2.0, help="sampling interval of the main thread")
    p.add_argument("--seed", type=int, default=0, help="schedule and frames seed")
    p.add_argument("--work-dir", help="keep the base, adapters and server log here (default: a temporary folder)")
    p.add_argument("--out", help="also write the JSON to this file")
    p.add_argument("--stacks-out", help="write the collapsed stacks (flame-graph input) to this text file")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last stdout line")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["_serve"]:
        return serve_sampled(argv[1:])
    args = build_parser().parse_args(argv)
    if args.robots < 1 or not (0 < args.rate <= 1000) or args.seconds <= 0 or args.adapters < 1 \
            or not (0.2 <= args.interval_ms <= 100):
        print("tail-bench cpu-profile: --robots and --adapters must be >= 1, --rate in (0, 1000], --seconds > 0, "
              "--interval-ms in [0.2, 100]", file=sys.stderr)
        return 2
    if args.work_dir:
        Path(args.work_dir).mkdir(parents=True, exist_ok=True)
        result = run(args, Path(args.work_dir))
    else:
        with tempfile.TemporaryDirectory(prefix="tail-bench-profile-") as tmp:
            result = run(args, Path(tmp))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    if args.json:
        print(json.dumps(result))
    else:
        main_t = result["main_thread"]
        print(f"{result['robots']} robots at {result['rate_hz']:g} Hz: server {result['plain']['server_cpu_ms_per_reply']}"
              f" ms CPU/reply unsampled, {result['sampled']['server_cpu_ms_per_reply']} sampled; main thread:")
        for cat, ms in main_t["categories_ms_per_reply"].items():
            print(f"  {ms:8.3f} ms  {cat}")
        for name, ms in result["threads_ms_per_reply"].items():
            print(f"  thread {name}: {ms} ms/reply")
    return 0


if __name__ == "__main__":
    sys.exit(main())
