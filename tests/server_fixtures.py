"""tail-serve for in-process and end-to-end server tests: a stand-in for zenoh.Query, a
random request, a served folder with a client that has seen the replica come up, and a
tail-router (the files and the process come from bench.testkit, which the bench shares)."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from bench.testkit import ServerProcess, observation
from tail_client.client import PolicyClient, PolicyError
from tail_client.protocol import ActRequest
from tail_client.zenoh_config import client_settings, free_port, local_endpoint


def request(adapter_id: str, session_id: str, step: int, rng: np.random.Generator, image_size: int = 128,
            instruction: str = "pick up the bowl") -> ActRequest:
    images, state = observation(rng, image_size)
    return ActRequest(adapter_id, session_id, step, images, state, instruction, client_time_ns=time.time_ns())


class FakeQuery:
    """Stands in for zenoh.Query in in-process tests: carries a payload, keeps the one reply
    (and the encoding it was sent with)."""
    key_expr = "tail/act"

    def __init__(self, data: bytes = b""):
        self._request = bytes(data)
        self.payload = self  # zenoh's query.payload.to_bytes()
        self.data: bytes | None = None
        self.encoding: str | None = None

    def to_bytes(self) -> bytes:
        return self._request

    def reply(self, key_expr, data: bytes, encoding=None) -> None:
        assert self.data is None, "two replies to one query"
        self.data, self.encoding = bytes(data), None if encoding is None else str(encoding)

    def drop(self) -> None:
        pass


class ServerDidNotStart(RuntimeError):
    """tail-serve did not answer in time; the message ends with its log."""


@dataclass
class ServedFolder:
    proc: ServerProcess
    client: PolicyClient          # has seen the replica come up
    port: int
    events: list[dict] = field(default_factory=list)   # every <ns>/events sample, in order


@contextmanager
def served_folder(base: Path, folder: Path, log_path: Path, *, extra: list[str] | None = None,
                  replica_id: str = "", wait_s: float = 60.0) -> Iterator[ServedFolder]:
    """tail-serve on `folder` at a free loopback port, with a client subscribed to its events
    once it answers; on exit the client closes and the server is stopped (SIGTERM) unless the
    caller stopped it already (to check its exit code)."""
    port = free_port()
    proc = ServerProcess(base, folder, port, log_path, extra=extra, replica_id=replica_id).start()
    client = PolicyClient("tail", client_settings([local_endpoint(port)]), timeout_s=20)
    served = ServedFolder(proc, client, port)
    sub = client.subscribe_events(served.events.append)
    try:
        try:
            client.wait_for_replicas(timeout_s=wait_s)
        except PolicyError:
            raise ServerDidNotStart("server did not come up: " + proc.log()[-3000:]) from None
        yield served
    finally:
        sub.undeclare()
        client.close()
        proc.stop()


def overwrite_in_place(path: Path, data: bytes, chunks: int, pause_s: float) -> None:
    """New bytes over the old file, same size, no truncation, no rename, a chunk at a time
    with a pause after each: a torn file while it runs."""
    step = -(-len(data) // chunks)
    with open(path, "r+b") as f:
        for i in range(0, len(data), step):
            f.seek(i)
            f.write(data[i:i + step])
            f.flush()
            os.fsync(f.fileno())
            time.sleep(pause_s)


def start_router(log_path, attempts: int = 3, timeout_s: float = 60.0):
    """A router that is listening before anything dials it: replicas in Zenoh client mode
    fail at once (no retry) when the router is not up yet, which a loaded machine makes
    possible. It listens on a socket of its own (local_endpoint of a free port's number;
    -> (process, that number)), its stderr goes to a file (an unread pipe could fill and
    stall it), and a start that fails is retried with another number."""
    for _ in range(attempts):
        port = free_port()
        log = open(log_path, "w")
        router = subprocess.Popen([sys.executable, "-m", "server.wire.router", "--listen", local_endpoint(port)],
                                  stdout=subprocess.DEVNULL, stderr=log, text=True)
        router.log = log
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and router.poll() is None:
            if "listening" in log_path.read_text():
                return router, port
            time.sleep(0.05)
        router.kill()
        router.wait()
        log.close()
    raise RuntimeError(f"the Zenoh router did not start: {log_path.read_text()[-500:]}")
