"""tail-serve: serve one frozen base and a folder of hot-swapped adapters over Zenoh.

    tail-serve --base base.safetensors --adapters adapters/ [--preset small] [--dtype bfloat16]

Drop `NAME.safetensors` into the adapter folder (write NAME.safetensors.tmp, then rename)
and requests for adapter id NAME are served by it; replace it to publish a new version.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import stat
import sys
from pathlib import Path

from toolbox.command_line import JsonFormatter, add_log_json, parser, run
from policy.config import PRESETS
from server.process.app import ServeConfig, Server, StartupError, TextFormatter, log


# Types of the options: each refuses a bad value with one line before anything starts (exit 2).
def _int(low: int, high: int | None = None, what: str = ""):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"{value} is out of range ({what or f'{low} or more'})")
        return value
    return parse


def _float(low: float, inclusive: bool = False, what: str = ""):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value) or value < low or (value == low and not inclusive):
            raise argparse.ArgumentTypeError(f"{text} is out of range ({what or f'over {low:g}'})")
        return value
    return parse


def _namespace(text: str) -> str:
    chunks = text.strip("/").split("/")
    if not text.strip("/") or any(not c or any(x in c for x in "*$?# ") for c in chunks):
        raise argparse.ArgumentTypeError(f"{text!r} is not a plain key prefix (chunks like 'tail' or 'lab/robot1': "
                                         f"no empty chunk, no * $ ? # or spaces)")
    return text.strip("/")


def _kind(mode: int) -> str:
    return ("a directory" if stat.S_ISDIR(mode) else "a character device" if stat.S_ISCHR(mode) else
            "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a regular file")


def _path(want_dir: bool):
    def parse(text: str) -> Path:
        try:
            mode = os.stat(text).st_mode
        except FileNotFoundError:
            raise argparse.ArgumentTypeError(f"{text} does not exist") from None
        except OSError as exc:
            raise argparse.ArgumentTypeError(f"{text}: {exc.strerror}") from None
        if want_dir and not stat.S_ISDIR(mode):
            raise argparse.ArgumentTypeError(f"{text} is not a folder ({_kind(mode)})")
        if not want_dir and not stat.S_ISREG(mode):
            raise argparse.ArgumentTypeError(f"{text} is not a regular file ({_kind(mode)})")
        return Path(text)
    return parse


PORT = _int(1, 65535, "a TCP port, 1-65535")
SOCKET = _int(1, 65535, "1-65535")


def build_parser() -> argparse.ArgumentParser:
    p = parser("tail-serve", __doc__)
    # one line, not argparse's usage block: the reason and where to look
    p.error = lambda message: p.exit(2, f"tail-serve: {message} (tail-serve --help lists the options)\n")
    p.add_argument("--base", required=True, type=_path(False), help="base checkpoint (base.safetensors)")
    p.add_argument("--adapters", required=True, type=_path(True), help="folder of NAME.safetensors adapter files, watched")
    p.add_argument("--preset", choices=sorted(PRESETS), help="refuse a base not built with this preset")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32", help="compute dtype")
    p.add_argument("--namespace", type=_namespace, default="tail", help="Zenoh key prefix")
    p.add_argument("--port", type=SOCKET, default=7447,
                   help="with the built-in Zenoh config, listen on the Unix socket <run dir>/PORT.sock, "
                        "which only this user can open (docs/SERVING_SECURITY.md)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="also dial this Zenoh endpoint, e.g. tcp/127.0.0.1:7446 (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE", help="json5 Zenoh config (routers, TLS, access control); "
                                                          "replaces --port/--connect")
    p.add_argument("--replica-id", default="", help="this replica's key chunk (default: host-pid-random)")
    p.add_argument("--max-adapters", type=_int(1), default=64, help="resident adapters before LRU unloading")
    p.add_argument("--max-adapter-mb", type=_float(0), default=2048, help="resident adapter bytes before LRU unloading")
    p.add_argument("--max-batch", type=_int(1), default=16, help="requests per forward pass")
    p.add_argument("--max-wait-ms", type=_float(0, inclusive=True, what="0 or more"), default=5.0,
                   help="longest a batch waits for sessions whose next step is due, or for an older request's load")
    p.add_argument("--session-ttl", type=_float(0), default=300.0, help="seconds before an idle session is dropped")
    p.add_argument("--max-sessions", type=_int(1), default=1024,
                   help="episodes kept at once (least recently used dropped; ~0.8 MB each at 128 px)")
    p.add_argument("--max-session-mb", type=_float(0), default=256.0,
                   help="memory for all sessions' kept frames and tokens (idle sessions dropped first)")
    p.add_argument("--max-adapter-file-mb", type=_float(0), default=256.0,
                   help="adapter files larger than this are rejected without being read")
    # under 10 ms an idle server spends a core scanning the folder
    p.add_argument("--poll-ms", type=_float(10, inclusive=True, what="10 ms or more"), default=150.0,
                   help="adapter folder scan interval")
    p.add_argument("--threads", type=_int(0, 4096, "0-4096"), default=0,
                   help="torch threads (0: all cores for a base over 20M parameters, else cores - 1)")
    p.add_argument("--preload", action="store_true",
                   help="load adapters at start (up to --max-adapters) instead of on first request")
    p.add_argument("--pin", action="append", default=[], metavar="NAME",
                   help="keep adapter NAME resident: loaded at start, never unloaded (repeatable)")
    p.add_argument("--load-timeout-ms", type=_float(0), default=2000.0,
                   help="longest a request waits for its adapter's tensors to load (then adapter_loading)")
    p.add_argument("--max-load-waiters", type=_int(1), default=256,
                   help="requests that may wait for adapter loads at once (the next is answered overloaded)")
    p.add_argument("--metrics-port", type=_int(0, 65535, "a TCP port, 1-65535, or 0 for none"), default=0,
                   help="serve per-adapter metrics in the Prometheus text format on 127.0.0.1:PORT/metrics")
    p.add_argument("--step-graphs", type=_int(0), default=4, metavar="N",
                   help="traced graphs of the steady one-session step kept, one per adapter layout (0: none)")
    p.add_argument("--naive", action="store_true",
                   help="baseline: one request at a time, its adapter copied into the model per request")
    p.add_argument("--summary-s", type=_float(0), default=10.0, help="seconds between summary log lines")
    add_log_json(p)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def setup_logging(as_json: bool, verbose: bool) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if as_json else TextFormatter())
    log.handlers[:] = [handler]
    log.setLevel(logging.DEBUG if verbose else logging.INFO)
    log.propagate = False


def main(argv: list[str] | None = None) -> int:
    return run(_main, argv)


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_json, args.verbose)
    try:
        cfg = ServeConfig(base=args.base, adapters=args.adapters, preset=args.preset, dtype=args.dtype,
                          namespace=args.namespace, port=args.port, connect=args.connect,
                          zenoh_config=args.zenoh_config, replica_id=args.replica_id,
                          max_adapters=args.max_adapters, max_adapter_mb=args.max_adapter_mb,
                          max_batch=args.max_batch, max_wait_ms=args.max_wait_ms, session_ttl_s=args.session_ttl,
                          max_sessions=args.max_sessions, max_session_mb=args.max_session_mb,
                          max_adapter_file_mb=args.max_adapter_file_mb,
                          poll_ms=args.poll_ms, threads=args.threads, naive=args.naive, preload=args.preload,
                          summary_s=args.summary_s, pins=args.pin, load_timeout_ms=args.load_timeout_ms,
                          max_load_waiters=args.max_load_waiters, metrics_port=args.metrics_port,
                          step_graphs=args.step_graphs)
    except ValueError as exc:
        print(f"tail-serve: {exc}", file=sys.stderr)
        return 2
    server = Server(cfg)
    signal.signal(signal.SIGTERM, lambda *_: server.request_stop())
    signal.signal(signal.SIGINT, lambda *_: server.request_stop())
    try:
        server.load()
        server.open()
    except Exception as exc:  # whatever fails at start-up: one line, and nothing left open or bound
        reason = str(exc) if isinstance(exc, StartupError) else f"cannot start ({type(exc).__name__}: {exc})"
        print(f"tail-serve: {' '.join(reason.split())}", file=sys.stderr)
        server.close()
        return 1
    try:
        server.serve_forever()
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
