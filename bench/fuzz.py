"""tail-bench fuzz: hostile requests against a real tail-serve; it must answer every one and stay up.

Starts `tail-serve` on a fresh random `small` base with one LoRA adapter, sends --cases
payloads from bench.fuzz_cases's seeded generator (every named case first, then random draws)
to its act key from --clients concurrent senders (so malformed requests share batches
with valid ones), and reports: answered, act replies, error replies by code, undecodable
replies, unanswered requests, NaN actions sent (must be 0), crashes (the process exited;
it is restarted and the run goes on; must be 0), tracebacks in the server's log, the
server's RSS before, every 500 cases and after, and whether a fixed valid request gets
the same action before and after.

    tail-bench fuzz --cases 10000 --json
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from toolbox import command_line
from policy.config import PRESETS
from bench import fuzz_cases
from bench.testkit import ServerProcess, make_adapter, make_base
from bench.server_run import rss_mb, wait_serving
from tail_client.client import PolicyClient, PolicyError
from tail_client.zenoh_config import client_settings, free_port, local_endpoint


def say(msg: str) -> None:
    print(f"[fuzz bench] {msg}", file=sys.stderr, flush=True)


def build_parser() -> argparse.ArgumentParser:
    p = command_line.parser("tail-bench fuzz", __doc__)
    p.add_argument("--cases", type=int, default=10000, help="payloads to send")
    p.add_argument("--seed", type=int, default=0, help="generator seed (same seed, same payloads)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="small", help="model preset of the served base")
    p.add_argument("--clients", type=int, default=4,
                   help="concurrent senders (so bad requests share batches with good ones)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each reply")
    p.add_argument("--work-dir", type=Path, help="folder for the base, adapter and server log (default: a temp dir)")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    return p


class Target:
    """The server under test; restarted if it ever dies (each death is a crash)."""

    def __init__(self, root: Path, port: int):
        self.root, self.port, self.crashes, self.logs = root, port, 0, []
        self.proc = None

    def start(self) -> None:
        log = self.root / f"serve{len(self.logs)}.log"
        self.logs.append(log)
        self.proc = ServerProcess(self.root / "base.safetensors", self.root / "adapters", self.port, log,
                                  replica_id="fuzz").start()

    def check(self) -> bool:
        """True if alive; else count the crash and restart."""
        if self.proc.proc.poll() is None:
            return True
        self.crashes += 1
        say(f"tail-serve exited with rc {self.proc.proc.returncode}; restarting")
        self.proc.stop()
        self.start()
        return False


def run(args, root: Path) -> dict:
    (root / "adapters").mkdir(exist_ok=True)
    model, fp = make_base(root / "base.safetensors", args.preset)
    make_adapter(root / "adapters" / "a.safetensors", model, fp, "lora")
    target = Target(root, free_port())
    target.start()
    client = PolicyClient("tail", client_settings([local_endpoint(target.port)]), timeout_s=args.timeout)
    try:
        wait_serving(target.proc, client, timeout_s=120)
        size = model.cfg.image_size
        probe = [client.act(fuzz_cases.probe_request(size, a, f"probe-{a}")).action for a in ("base", "a")]
        rss_before = rss_mb(target.proc.proc.pid)
        tally, chunk, trace = fuzz_cases.Tally(), 500, []
        payloads = list(fuzz_cases.cases(args.seed, args.cases, size, ("base", "a")))
        for i in range(0, len(payloads), chunk):
            start = time.perf_counter()
            part = payloads[i:i + chunk]
            with ThreadPoolExecutor(args.clients) as pool:
                for t in pool.map(lambda k: fuzz_cases.run(client, "fuzz", part[k::args.clients], args.timeout),
                                  range(args.clients)):
                    tally.merge(t)
            tally.seconds += time.perf_counter() - start
            if not target.check():
                wait_serving(target.proc, client, timeout_s=120)
            trace.append(rss_mb(target.proc.proc.pid))
            say(f"{tally.sent}/{args.cases} sent, {tally.answered} answered, {tally.unanswered} unanswered, "
                f"server RSS {trace[-1]} MB")
        rss_after = rss_mb(target.proc.proc.pid)
        alive = target.check()
        health = client.health("fuzz")
        after = [client.act(fuzz_cases.probe_request(size, a, f"probe-{a}")).action for a in ("base", "a")]
        same = max(float(np.abs(x - y).max()) for x, y in zip(probe, after))
    finally:
        client.close()
        rc = target.proc.stop()
    tracebacks = sum(log.read_text().count("Traceback") for log in target.logs)
    named = {k: dict(v) for k, v in tally.by_kind.items() if k in {n for n, _ in fuzz_cases.Generator().named()}}
    return {**tally.as_dict(), "crashes": target.crashes, "server_log_tracebacks": tracebacks,
            "alive_after": alive, "stop_rc": rc,
            "health_after": health.get("status"), "rss_mb_before": rss_before, "rss_mb_after": rss_after,
            "rss_mb_every_500": trace, "sessions_after": health.get("sessions"),
            "session_mb_after": health.get("session_mb"),
            "probe_max_abs_diff": same, "cases_per_s": round(tally.sent / max(tally.seconds, 1e-9), 1),
            "named_cases": named, "seed": args.seed, "preset": args.preset, "clients": args.clients}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.cases < 1 or args.clients < 1:
        print("tail-bench fuzz: --cases and --clients must be >= 1", file=sys.stderr)
        return 2
    try:
        if args.work_dir:
            args.work_dir.mkdir(parents=True, exist_ok=True)
            out = run(args, args.work_dir)
        else:
            with tempfile.TemporaryDirectory(prefix="tail-fuzz-") as tmp:
                out = run(args, Path(tmp))
    except (PolicyError, RuntimeError) as exc:
        print(f"tail-bench fuzz: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>22}: {v}")
    bad = out["crashes"] or out["unanswered"] or out["undecodable_replies"] or out["non_finite_actions"]
    return 1 if bad else 0
