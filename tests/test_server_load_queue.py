"""The adapter load queue: a load held up by a slow file read delays only its own requests.

In process (the serving loop on a thread of its own, real files, the real engine): while one
cold adapter's file reads slowly, a resident adapter's client keeps stepping and another
cold request arrives; that one is served once its own load ends, not after the slow one,
and no request fails while the slow load is in flight, though it outlasts --load-timeout-ms.
Loads that requests ask for run before a folder scan's; each load's times are recorded.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import torch

from bench.testkit import make_adapter_files, make_base
from server.store import folder as folder_io
from server.scheduling.batcher import Batcher
from server.engine.engine import Engine
from server.store.loader import LoaderThread, summarize
from server.wire.sessions import SessionTable
from server.store.store import AdapterStore, safetensors_indexer, safetensors_loader
from server.scheduling.waiting import WaitRoom
from tail_client.protocol import ActReply, ErrorReply, decode, encode
from tests.server_fixtures import FakeQuery, request

SLOW_S = 1.5          # the slow file's read (between --load-timeout-ms and twice it)
TIMEOUT_S = 1.0       # --load-timeout-ms of the test's server (the slow load outlasts it)


class _Channel:
    """Stands in for a queryable's FIFO channel (try_recv), fed from any thread."""

    def __init__(self):
        self.queries: list = []
        self.lock = threading.Lock()

    def try_recv(self):
        with self.lock:
            return self.queries.pop(0) if self.queries else None

    def send(self, query) -> None:
        with self.lock:
            self.queries.append(query)


def _answer(query: FakeQuery, timeout_s: float = 20.0) -> tuple[object, float]:
    """(the decoded reply, time.monotonic() when it was seen)."""
    deadline = time.monotonic() + timeout_s
    while query.data is None:
        assert time.monotonic() < deadline, "no reply"
        time.sleep(0.001)
    return decode(query.data, (ActReply, ErrorReply)), time.monotonic()


def test_a_slow_read_holds_up_only_its_own_adapter(tmp_path, monkeypatch):
    model, fp = make_base(tmp_path / "base.safetensors")
    model.requires_grad_(False)                              # frozen, as tail-serve holds it
    folder = tmp_path / "adapters"
    folder.mkdir()
    make_adapter_files(folder, model, fp, 3, mix=(("lora", 1.0),))
    store = AdapterStore(folder, safetensors_loader(fp, torch.float32, model.cfg), fp,
                         indexer=safetensors_indexer(fp, model.cfg))
    store.initial_scan()
    store.load("ad2")                                        # resident: the stepping client's
    read, slow_read = folder_io.read_regular, {}

    def read_regular(path, *args, **kwargs):
        if path.name == "ad0.safetensors":                   # one file on a slow disk
            time.sleep(SLOW_S)
            slow_read["ended"] = time.monotonic()
        return read(path, *args, **kwargs)

    monkeypatch.setattr(folder_io, "read_regular", read_regular)
    batcher = Batcher(Engine(model, torch.float32), store, SessionTable(context=model.cfg.context), "t",
                      waiting=WaitRoom(timeout_s=TIMEOUT_S))
    channel, stop = _Channel(), threading.Event()
    batcher.attach([channel])
    store.start()
    loop = threading.Thread(target=batcher.serve, args=(stop,), daemon=True)
    loop.start()
    rng = np.random.default_rng(0)
    warm, warm_stop = [], threading.Event()

    def stepping() -> None:                                  # another adapter's robot, stepping on
        step = 0
        while not warm_stop.is_set():
            query = FakeQuery(encode(request("ad2", "warm", step, rng)))
            channel.send(query)
            warm.append(_answer(query))
            step += 1

    stepper = threading.Thread(target=stepping, daemon=True)
    try:
        stepper.start()
        while len(warm) < 3:
            time.sleep(0.01)
        slow = FakeQuery(encode(request("ad0", "slow", 0, rng)))
        sent_slow = time.monotonic()
        channel.send(slow)
        deadline = time.monotonic() + 10
        while store.loading_now() != "ad0":                  # its read is under way
            assert time.monotonic() < deadline
            time.sleep(0.001)
        cold = FakeQuery(encode(request("ad1", "cold", 0, rng)))
        channel.send(cold)
        cold_reply, cold_at = _answer(cold)
        slow_reply, slow_at = _answer(slow)
        warm_stop.set()
        stepper.join(timeout=20)
    finally:
        warm_stop.set()
        stop.set()
        loop.join(timeout=20)
        store.stop()

    records = {r["id"]: r for r in store.loads.records()}
    assert isinstance(cold_reply, ActReply) and cold_reply.adapter_id == "ad1", cold_reply
    assert isinstance(slow_reply, ActReply) and slow_reply.adapter_id == "ad0", slow_reply
    # the other cold request: served once its own load ended, while the slow one still read
    assert cold_at < slow_read["ended"] and cold_at - records["ad1"]["ended_ms"] / 1000 < 0.5
    assert records["ad1"]["started_ms"] - records["ad1"]["asked_ms"] < 300
    # the slow load outlasted --load-timeout-ms; it was in flight, so its request waited on
    assert slow_at - sent_slow > TIMEOUT_S + 0.2
    assert records["ad0"]["ended_ms"] - records["ad0"]["started_ms"] >= 1000 * SLOW_S
    during = [reply for reply, at in warm if sent_slow < at < slow_read["ended"]]
    assert all(isinstance(reply, ActReply) for reply, _ in warm) and len(during) >= 3, warm[-3:]
    assert all(records[a]["loaded"] and records[a]["lane"] == "request" for a in ("ad0", "ad1"))
    summary = store.loads.summary()
    assert summary["loads"] == 2 and summary["load_max_ms"] >= 1000 * SLOW_S
    assert set(summary) >= {"queue_wait_p50_ms", "queue_wait_p99_ms", "queue_wait_max_ms", "load_p50_ms", "load_p99_ms"}


def test_request_loads_go_before_a_folder_scans_and_each_is_recorded():
    """One worker busy: a scan's load queued first still starts after a request load asked later."""
    order, release = [], threading.Event()

    def load(adapter_id: str) -> bool:
        order.append(adapter_id)
        if adapter_id == "first":
            release.wait(10)
        return True

    loader = LoaderThread(load, lambda a: None, workers=1)
    loader.start()
    try:
        loader.want("first")
        while loader.current() != "first":
            time.sleep(0.001)
        scan = threading.Thread(target=loader.run_scan, args=("dropped", lambda: order.append("dropped")))
        scan.start()
        while not loader._scans:
            time.sleep(0.001)
        loader.want("cold")
        assert loader.progress("cold", 10.0) == "queued" and loader.progress("nothing", 10.0) is None
        release.set()
        scan.join(timeout=10)
    finally:
        loader.stop()
    assert order == ["first", "cold", "dropped"]
    records = loader.records()
    assert [(r["id"], r["lane"]) for r in records] == [("first", "request"), ("cold", "request"), ("dropped", "scan")]
    assert all(r["asked_ms"] <= r["started_ms"] <= r["ended_ms"] for r in records)
    assert summarize(records)["loads"] == 2 and summarize(records, None)["loads"] == 3


def test_a_loading_reply_says_when_to_retry_and_older_replies_still_decode():
    reply = decode(encode(ErrorReply("adapter_loading", "still loading", "s", 3, retry_after_ms=120)))
    assert reply.retry_after_ms == 120 and reply.code == "adapter_loading"
    plain = encode(ErrorReply("overloaded", "busy"))
    assert b"retry_after_ms" not in plain and decode(plain).retry_after_ms is None
