"""What every serving bench shares: a tail-serve process started and waited for, a percentile
that keeps NaN for no values, and a process's CPU seconds (bench.serve and bench.capacity both
use them; here, below both, so neither imports the other)."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from toolbox.percentile import percentile
from server.testkit import ServerProcess
from tail_client.client import PolicyClient, PolicyError
from tail_client.zenoh_config import client_settings, free_port, local_endpoint


def pct(values: list[float], q: float) -> float:
    """toolbox.percentile at the fraction q; NaN, which arithmetic carries, where there are no values."""
    value = percentile(values, 100 * q)
    return float("nan") if value is None else value


def start_server(files: dict, root: Path, name: str, args: argparse.Namespace, extra: list[str]) -> tuple:
    port = free_port()
    server_args = ["--dtype", args.dtype, "--preload", *extra]
    if args.threads:
        server_args += ["--threads", str(args.threads)]
    proc = ServerProcess(files["base"], files["folder"], port, root / f"{name}.log", extra=server_args,
                         namespace=f"bench{name}").start()
    client = PolicyClient(f"bench{name}", client_settings([local_endpoint(port)]), timeout_s=30)
    try:
        client.wait_for_replicas(timeout_s=180)
    except PolicyError:
        client.close()
        proc.stop()
        raise RuntimeError(f"{name} server did not start: {proc.log()[-500:]}") from None
    return proc, client


def process_cpu_s(pid: int | None = None) -> float:
    """CPU seconds (user + system) used so far by process `pid` (None: this one), all threads."""
    if pid is None:
        t = os.times()
        return t.user + t.system
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")
