"""The batcher's intake: queries taken from channels, and batches that wait only for prompt sessions."""
import time
from types import SimpleNamespace

import numpy as np

from server.scheduling.batcher import Arrivals, Batcher
from tail_client.protocol import ActRequest, ErrorReply, decode, encode
from tests.server_fixtures import FakeQuery


class _Channel:
    """A FIFO channel whose queries become visible at given times (perf_counter)."""

    def __init__(self):
        self.items: list[tuple[float, FakeQuery]] = []

    def add(self, at: float, query: FakeQuery) -> None:
        self.items.append((at, query))
        self.items.sort(key=lambda x: x[0])

    def try_recv(self):
        if self.items and self.items[0][0] <= time.perf_counter():
            return self.items.pop(0)[1]
        return None


def _query(session: str, step: int = 1) -> FakeQuery:
    images = np.zeros((2, 32, 32, 3), np.uint8)
    return FakeQuery(encode(ActRequest("base", session, step, images, np.zeros(9, np.float32))))


def _batcher(max_wait_ms: float = 50.0) -> tuple[Batcher, _Channel]:
    engine = SimpleNamespace(cfg=SimpleNamespace(image_size=32))
    b = Batcher(engine, store=None, sessions=None, replica_id="t", max_batch=16, max_wait_ms=max_wait_ms)
    channel = _Channel()
    b.attach([channel])
    return b, channel


def test_arrivals_counts_prompt_sessions_until_they_come_back():
    a = Arrivals()
    a.replied("fast", 0.0)
    a.arrived("fast", 0.004)          # came back 4 ms after its reply: prompt
    a.replied("slow", 0.0)
    a.arrived("slow", 0.100)          # a 10 Hz robot: not prompt
    a.replied("fast", 0.200)
    a.replied("slow", 0.200)
    assert a.awaited(0.201) == 1      # only the prompt one is waited for
    a.arrived("fast", 0.203)
    assert a.awaited(0.204) == 0
    a.replied("fast", 0.300)
    assert a.awaited(0.300 + Arrivals.PROMPT_S + 0.001) == 0   # gone quiet: no longer awaited


def test_batch_waits_for_prompt_sessions_and_closes_when_they_are_in():
    b, channel = _batcher(max_wait_ms=200.0)
    now = time.perf_counter()
    for s in ("a", "b", "c"):           # three closed-loop clients, seen as prompt before
        b.arrivals.replied(s, now - 0.010)
        b.arrivals.arrived(s, now - 0.009)
        b.arrivals.replied(s, now)
    channel.add(now + 0.001, _query("a"))
    channel.add(now + 0.010, _query("b"))
    channel.add(now + 0.020, _query("c"))
    batch = b._collect(wait_s=1.0)
    took = time.perf_counter() - now
    assert sorted(p.request.session_id for p in batch) == ["a", "b", "c"]
    assert took < 0.15, f"waited {took:.3f} s: should close as soon as the last prompt session is in"


def test_batch_does_not_wait_for_a_lone_client_or_slow_sessions():
    b, channel = _batcher(max_wait_ms=200.0)
    now = time.perf_counter()
    b.arrivals.replied("robot", now - 0.2)
    b.arrivals.arrived("robot", now - 0.1)       # 100 ms between reply and next step: not prompt
    b.arrivals.replied("robot", now)
    b.arrivals.replied("solo", now - 0.01)
    b.arrivals.arrived("solo", now - 0.009)
    b.arrivals.replied("solo", now)
    channel.add(now, _query("solo"))
    batch = b._collect(wait_s=1.0)
    assert [p.request.session_id for p in batch] == ["solo"]
    assert time.perf_counter() - now < 0.1


def test_malformed_query_is_answered_at_intake_and_never_queued():
    b, channel = _batcher()
    bad = FakeQuery(b"not a tail message")
    channel.add(0.0, bad)
    assert b.poll() == 1 and not b.queue
    reply = decode(bad.data, (ErrorReply,))
    assert reply.code == "bad_request" and bad.encoding == "application/json"
