"""A minimal Zenoh router for machines without `zenohd`: `tail-router --listen ENDPOINT` (or `python -m server.wire.router`).

Replicas and clients run in client mode and dial it (docs/SERVING.md, "Two machines, through a router"); the router
forwards each query to the replica key it names, and any session that reaches it may declare a replica: by default it
listens on the Unix socket <run dir>/7446.sock, which only this user can open (tail_client.zenoh_config); a TCP `--listen`
admits whoever reaches that address (docs/SERVING_SECURITY.md). `zenohd` from the Zenoh project does the
same job with more features (admin space, plugins, TLS) and is the choice for production.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def router_json5(listen: list[str], connect: list[str]) -> str:
    return json.dumps({"mode": "router", "listen": {"endpoints": listen}, "connect": {"endpoints": connect},
                       "scouting": {"multicast": {"enabled": False}}})


def build_parser() -> argparse.ArgumentParser:
    from toolbox.command_line import parser

    p = parser("tail-router", __doc__)
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7446 (repeatable; default the Unix socket "
                        "<run dir>/7446.sock, this user's alone)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="another router to dial")
    p.add_argument("--json", action="store_true",
                   help='once listening, print {"listening": [ENDPOINT, ...]} as one JSON line on stdout '
                        '(on failure {"error": REASON})')
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import zenoh

    from toolbox.command_line import print_json
    from tail_client.zenoh_config import _one_line, check_sockets, local_endpoint

    listen = args.listen or [local_endpoint(7446)]
    try:
        check_sockets(listen, args.connect)
        session = zenoh.open(zenoh.Config.from_json5(router_json5(listen, args.connect)))
    except Exception as exc:
        reason = f"cannot start on {', '.join(listen)}: {_one_line(exc)}"
        print(f"tail-router: {reason}", file=sys.stderr)
        if args.json:
            print_json({"error": reason})
        return 1
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print(f"zenoh router listening on {', '.join(listen)}", file=sys.stderr, flush=True)
    if args.json:
        print_json({"listening": listen})
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
