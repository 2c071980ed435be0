"""What docs/INTERFACES.md says tail-serve sends, and tail-router's own lines, against the code."""
from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _sent_events() -> set[str]:
    names = set()
    for path in (ROOT / "server").rglob("*.py"):
        src = path.read_text()
        names |= set(re.findall(r'"event": "([a-z_]+)"', src))
        for a, b in re.findall(r'event = "([a-z_]+)" if .* else "([a-z_]+)"', src):
            names |= {a, b}
    return names


def test_interfaces_lists_exactly_the_events_the_server_sends():
    row = next(line for line in (ROOT / "docs" / "INTERFACES.md").read_text().splitlines()
               if line.startswith("| `<ns>/events`"))
    listed = {n for n in re.findall(r"`([^`]+)`", row) if not n.startswith("<") and n != "info"}
    sent = _sent_events()
    assert {"loaded", "replaced", "rejected", "removed", "evicted"} <= sent
    assert listed == sent, (sorted(listed - sent), sorted(sent - listed))


def test_router_errors_and_json_name_the_command(tmp_path):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        out = subprocess.run([sys.executable, "-m", "server.wire.router", "--json", "--listen",
                              f"tcp/127.0.0.1:{taken.getsockname()[1]}"],
                             capture_output=True, text=True, timeout=60, cwd=ROOT)
    finally:
        taken.close()
    assert out.returncode == 1 and out.stderr.startswith("tail-router: cannot start on"), out.stderr
    assert "server.wire.router" not in out.stderr and "Traceback" not in out.stderr
    assert json.loads(out.stdout.splitlines()[-1])["error"].startswith("cannot start on")
