"""tail-serve's command line: a bad value is refused in one line, exit 2, before anything starts;
a start-up that fails after that exits 1 in one line and leaves no socket behind."""
from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from server.process.cli import build_parser
from tail_client.zenoh_config import free_port, local_endpoint, socket_path

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("args,reason", [
    (["--metrics-port", "70000"], "out of range (a TCP port, 1-65535, or 0 for none)"),
    (["--port", "-1"], "out of range (1-65535)"),
    (["--port", "99999"], "out of range (1-65535)"),
    (["--port", "http"], "'http' is not an integer"),
    (["--threads", "-2"], "out of range (0-4096)"),
    (["--namespace", "a/*"], "not a plain key prefix"),
    (["--namespace", "a//b"], "not a plain key prefix"),
    (["--poll-ms", "0"], "out of range (10 ms or more)"),
    (["--poll-ms", "nan"], "out of range"),
    (["--max-batch", "0"], "out of range (1 or more)"),
    (["--load-timeout-ms", "-5"], "out of range (over 0)"),
    (["--base", "/dev/zero"], "/dev/zero is not a regular file (a character device)"),
    (["--base", "/no/such/base.safetensors"], "does not exist"),
    (["--adapters", "/dev/null"], "is not a folder"),
])
def test_bad_values_are_refused_in_one_line(args, reason, tmp_path, capsys):
    base = tmp_path / "base.safetensors"
    base.write_bytes(b"")
    argv = ["--base", str(base), "--adapters", str(tmp_path)] + args
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(argv)
    err = capsys.readouterr().err
    assert info.value.code == 2 and reason in err and err.count("\n") == 1 and err.startswith("tail-serve: "), err


def test_the_command_exits_2_at_once(tmp_path):
    base = tmp_path / "base.safetensors"
    base.write_bytes(b"")
    for args in (["--metrics-port", "70000"], ["--threads", "-2"], ["--namespace", "a/*"]):
        out = subprocess.run([sys.executable, "-m", "server.process.cli", "--base", str(base), "--adapters", str(tmp_path),
                              *args], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert out.returncode == 2 and out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr


@pytest.mark.slow
def test_a_taken_metrics_port_exits_1_and_leaves_no_socket(tmp_path):
    from bench.testkit import make_base

    make_base(tmp_path / "base.safetensors")
    (tmp_path / "ad").mkdir()
    port = free_port()
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        start = time.monotonic()
        out = subprocess.run([sys.executable, "-m", "server.process.cli", "--base", str(tmp_path / "base.safetensors"),
                              "--adapters", str(tmp_path / "ad"), "--port", str(port),
                              "--metrics-port", str(taken.getsockname()[1])],
                             capture_output=True, text=True, timeout=120, cwd=ROOT)
    finally:
        taken.close()
    assert out.returncode == 1 and "--metrics-port" in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert [line for line in out.stderr.splitlines() if line.startswith("tail-serve: ")][-1].count("--metrics-port")
    assert time.monotonic() - start < 60 and not socket_path(local_endpoint(port)).exists()
