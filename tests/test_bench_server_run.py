"""bench/server_run.py, what the serving benches share: a process's resident memory and CPU
seconds, and the wait for a started tail-serve that gives up with its log when it exits."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from bench.server_run import process_cpu_s, rss_mb, wait_serving


def test_rss_and_cpu_of_a_live_process_and_none_for_a_gone_one():
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    assert rss_mb(os.getpid()) > 10 and rss_mb(child.pid) is None
    assert process_cpu_s() > 0 and process_cpu_s(os.getpid()) > 0


class _Exited:
    """A ServerProcess whose child has exited, and a client that sees no replica."""

    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
        self.proc.wait()

    def log(self):
        return "tail-serve: cannot read base.safetensors"

    def replicas(self):
        return []


def test_wait_serving_gives_up_with_the_log_when_the_server_exits():
    exited = _Exited()
    with pytest.raises(RuntimeError, match="cannot read base.safetensors"):
        wait_serving(exited, exited, timeout_s=30)
