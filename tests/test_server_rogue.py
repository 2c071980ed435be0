"""A forged replica on the default configuration: a local process that opens Zenoh in
client mode, dials tail-serve (or tail-router) and declares what a real replica declares, a
liveliness token `<ns>/alive/evil` and a queryable on `<ns>/replica/evil/act`. On
tcp/127.0.0.1 a process of any user took about half of the sessions (the server routes a
client-mode session's declarations to its peers); the default is now a Unix socket in a
folder only the server's user can open, so the kernel refuses any other user's process."""
from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench.testkit import ServerProcess, make_base
from tail_client.client import PolicyClient, PolicyError
from tail_client.protocol import ActReply, encode
from tail_client.zenoh_config import ZenohConfigError, check_sockets, client_settings, local_endpoint, run_dir, socket_path
from tests.server_fixtures import request, served_folder, start_router

ROGUE = Path(__file__).resolve().parent / "wire_clients" / "rogue_replica.py"
NOBODY = 65534
SESSIONS = 40
FORGED = encode(ActReply(action=np.full(7, 0.5, np.float32), adapter_id="base", adapter_version=1,
                         replica_id="evil"))
as_root = pytest.mark.skipif(os.geteuid() != 0, reason="runs the rogue as another user (nobody): needs root")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("rogue")
    (root / "adapters").mkdir()
    make_base(root / "base.safetensors")
    with served_folder(root / "base.safetensors", root / "adapters", root / "serve.log", replica_id="real") as s:
        yield {"root": root, "port": s.port, "endpoint": local_endpoint(s.port)}


class Rogue:
    """tests/wire_clients/rogue_replica.py as its own process, as `uid` (None: this user)."""

    def __init__(self, endpoint: str, uid: int | None):
        as_user = [] if uid is None else ["--as-uid", str(uid)]
        self.proc = subprocess.Popen([sys.executable, "-I", str(ROGUE), endpoint, *as_user], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd="/")
        self.proc.stdin.write(FORGED.hex() + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        assert line, f"the rogue did not start: {self.proc.stderr.read()[-2000:]}"
        self.status = json.loads(line)

    def stop(self) -> int:
        """The act queries it answered."""
        out, _ = self.proc.communicate(timeout=30)
        return json.loads(out.strip().splitlines()[-1])["forged"] if self.status["connected"] else 0


def _victim(endpoint: str) -> tuple[list[str], list[str]]:
    """The replicas a default client sees once a rogue has had time to be seen, and who
    answered each of SESSIONS new sessions."""
    rng = np.random.default_rng(0)
    with PolicyClient("tail", client_settings([endpoint]), timeout_s=20) as victim:
        victim.wait_for_replicas(timeout_s=60)
        deadline = time.monotonic() + 5
        while "evil" not in victim.replicas() and time.monotonic() < deadline:
            time.sleep(0.05)
        seen = victim.replicas()
        return seen, [victim.act(request("base", f"victim-{i}", 0, rng)).replica_id for i in range(SESSIONS)]


def _attack(endpoint: str, uid: int | None) -> tuple[dict, list[str], list[str], int]:
    rogue = Rogue(endpoint, uid)
    try:
        seen, answered = _victim(endpoint)
    finally:
        forged = rogue.stop()
    return rogue.status, seen, answered, forged


@pytest.mark.slow
@as_root
def test_client_mode_rogue_of_another_user_is_refused_and_the_replica_serves(served):
    status, seen, answered, forged = _attack(served["endpoint"], NOBODY)
    assert status["uid"] == NOBODY and not status["connected"], status
    assert status["socket_error"] == "Permission denied", status   # the kernel's refusal, not a broken rogue
    assert seen == ["real"] and answered == ["real"] * SESSIONS and forged == 0, (seen, answered.count("evil"))


@pytest.mark.slow
def test_the_same_rogue_as_the_servers_own_user_gets_in(served):
    """The control, and the limit of the default: a process of the server's own user is
    trusted (it could as well read the server's memory), so the rogue above failed on the
    socket's permissions alone."""
    status, seen, answered, forged = _attack(served["endpoint"], None)
    assert status["connected"] and seen == ["evil", "real"], (status, seen)
    assert 0 < answered.count("evil") == forged < SESSIONS


@pytest.mark.slow
def test_the_default_endpoint_is_an_owner_only_socket_and_nothing_else(served):
    sock = socket_path(served["endpoint"])
    assert sock.parent == run_dir() and stat.S_ISSOCK(sock.stat().st_mode)
    folder = sock.parent.stat()
    assert folder.st_uid == os.geteuid() and stat.S_IMODE(folder.st_mode) == 0o700
    # no TCP listener on the number either: a client dialing tcp/127.0.0.1:<port> finds nothing
    with PolicyClient("tail", client_settings([f"tcp/127.0.0.1:{served['port']}"]), timeout_s=2) as outsider:
        with pytest.raises(PolicyError, match="0 of 1"):
            outsider.wait_for_replicas(timeout_s=3)


def test_socket_folders_must_be_this_users_alone(tmp_path):
    """A server listens only in a real folder of its user's, tightened to 0700; a client dials
    only into a folder no other user can write (root's too); neither follows a link."""
    own = tmp_path / "own"
    check_sockets([f"unixsock-stream/{own}/1.sock"], [])
    assert stat.S_IMODE(own.stat().st_mode) == 0o700
    wide = tmp_path / "wide"
    wide.mkdir(mode=0o755)
    check_sockets([], [f"unixsock-stream/{wide}/1.sock"])          # others may read: they cannot put a socket there
    check_sockets([f"unixsock-stream/{wide}/1.sock"], [])
    assert stat.S_IMODE(wide.stat().st_mode) == 0o700               # ... but to listen, not even open it
    (tmp_path / "link").symlink_to(own)
    writable = tmp_path / "writable"
    writable.mkdir()
    writable.chmod(0o777)
    for listen, connect in (([f"unixsock-stream/{tmp_path}/link/1.sock"], []),
                            ([], [f"unixsock-stream/{tmp_path}/link/1.sock"]),
                            ([], [f"unixsock-stream/{writable}/1.sock"])):
        with pytest.raises(ZenohConfigError, match="is not a folder of this user's"):
            check_sockets(listen, connect)
    check_sockets([], [f"unixsock-stream/{tmp_path}/not-yet/1.sock"])   # no server yet: dialing waits for it
    with pytest.raises(ZenohConfigError, match="longer than 107 bytes"):
        check_sockets([f"unixsock-stream/{tmp_path}/{'x' * 120}.sock"], [])


@as_root
def test_a_folder_of_another_user_is_refused_before_the_model_loads(tmp_path):
    runtime = tmp_path / "runtime"
    (runtime / "tail").mkdir(parents=True)
    os.chown(runtime / "tail", NOBODY, NOBODY)
    (tmp_path / "base.safetensors").write_bytes(b"never read")
    out = subprocess.run([sys.executable, "-m", "server.process.cli", "--base", str(tmp_path / "base.safetensors"),
                          "--adapters", str(tmp_path)], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parent.parent, env=dict(os.environ, XDG_RUNTIME_DIR=str(runtime)))
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("tail-serve: socket folder") and "is not a folder of this user's" in last, last


@pytest.mark.slow
@as_root
def test_a_router_takes_the_real_replica_and_refuses_another_users_rogue(served, tmp_path):
    """tail-router on a local socket: a real replica registers with the same declarations
    as the rogue (client mode, token, queryable) and serves; the rogue of another user is refused."""
    router, number = start_router(tmp_path / "router.log")
    endpoint = local_endpoint(number)
    config = tmp_path / "replica.json5"
    config.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    replica = ServerProcess(served["root"] / "base.safetensors", served["root"] / "adapters", 0,
                            tmp_path / "replica.log", replica_id="real", extra=["--zenoh-config", str(config)]).start()
    try:
        status, seen, answered, forged = _attack(endpoint, NOBODY)
    finally:
        stopped = replica.stop()
        router.terminate()
        router.wait(timeout=10)
        router.log.close()
    assert stopped == 0, replica.log()[-2000:]
    assert not status["connected"] and status["socket_error"] == "Permission denied", status
    assert seen == ["real"] and answered == ["real"] * SESSIONS and forged == 0, (seen, answered.count("evil"))
