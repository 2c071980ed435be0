"""tail-bench: measured speed, memory and size figures, one subcommand per part.

Each subcommand lives in its own module (bench/<name>.py, a hyphen in the name an underscore
in the module's) exposing main(argv) -> int,
and prints one JSON object as its last stdout line with --json.
"""
from __future__ import annotations

import importlib
import sys

from toolbox.command_line import package_version

SUBCOMMANDS = {
    "params": "parameter counts and adapter file sizes (paper table 4)",
    "render": "stock vs fast rendering frames/s and pixel difference",
    "serve": "tail-serve latency, throughput, batching and hot-swap figures",
    "train": "training samples/s and peak memory per method",
    "fuzz": "hostile requests against tail-serve: answered, error codes, crashes, RSS",
    "overfit": "one task's adapter, closed loop from its own demonstrations' init states",
    "step-graph": "one session's steps in process, eager against its step graph, per adapter kind",
    "gpu": "the CUDA figures in one JSON (scripts/gpu-check.sh); refuses without CUDA",
    "cpu-profile": "where a reply's server CPU goes, at a fixed number of open-loop robots",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "--version":
        print(f"tail-bench {package_version()}")
        return 0
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: tail-bench [--version] {" + ",".join(SUBCOMMANDS) + "} [options]\n")
        print(__doc__)
        for name, what in SUBCOMMANDS.items():
            print(f"  {name:<10} {what}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"tail-bench: unknown benchmark {name!r}; choose one of {', '.join(SUBCOMMANDS)}", file=sys.stderr)
        return 2
    return int(importlib.import_module(f"bench.{name.replace('-', '_')}").main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
