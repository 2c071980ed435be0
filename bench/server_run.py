"""What every serving bench shares: a tail-serve process started and waited for, a percentile
that keeps NaN for no values, a process's CPU seconds and resident memory (bench.serve,
bench.capacity, bench.fuzz and bench.serve_scale use them; here, below all of them, so none
imports another)."""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from toolbox.percentile import percentile
from bench.testkit import ServerProcess
from tail_client.client import PolicyClient, PolicyError
from tail_client.zenoh_config import client_settings, free_port, local_endpoint


def pct(values: list[float], q: float) -> float:
    """toolbox.percentile at the fraction q; NaN, which arithmetic carries, where there are no values."""
    value = percentile(values, 100 * q)
    return float("nan") if value is None else value


def wait_serving(proc: ServerProcess, client: PolicyClient, timeout_s: float = 180.0) -> None:
    """Until the server of `proc` answers `client` (a replica listed, its health "ok"). Raises
    RuntimeError with the log's tail if it exits first or `timeout_s` passes."""
    deadline = time.perf_counter() + timeout_s
    while True:
        try:
            if client.replicas() and client.health(timeout_s=2.0)["status"] == "ok":
                return
        except PolicyError:
            pass
        if time.perf_counter() > deadline or proc.proc.poll() is not None:
            raise RuntimeError(f"the server did not start: {proc.log()[-500:]}")
        time.sleep(0.01)


def start_server(files: dict, root: Path, name: str, args: argparse.Namespace, extra: list[str]) -> tuple:
    """A `tail-serve` on files["base"] and files["folder"] with the bench's --dtype and --threads,
    started and waited for (wait_serving); -> (ServerProcess, PolicyClient)."""
    port = free_port()
    server_args = ["--dtype", args.dtype, "--preload", *extra]
    if args.threads:
        server_args += ["--threads", str(args.threads)]
    proc = ServerProcess(files["base"], files["folder"], port, root / f"{name}.log", extra=server_args,
                         namespace=f"bench{name}").start()
    client = PolicyClient(f"bench{name}", client_settings([local_endpoint(port)]), timeout_s=30)
    try:
        wait_serving(proc, client)
    except RuntimeError as exc:
        client.close()
        proc.stop()
        raise RuntimeError(f"{name}: {exc}") from None
    return proc, client


def rss_mb(pid: int) -> float | None:
    """The resident memory of process `pid` in MB (VmRSS, to 0.1 MB); None if it cannot be read."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    return None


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
