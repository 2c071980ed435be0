"""A folder of hundreds of adapter files behind one base: a real tail-serve over Zenoh on
loopback, real safetensors files, a tiny LRU budget.

Start-up indexes the files without loading them; cold first requests load on the loader
thread while another adapter's client keeps stepping; a bad file dropped among them is
rejected when dropped, before anyone asks for it. In process: requests waiting for loads
are bounded (overloaded) and in time (adapter_loading, at twice --load-timeout-ms while the
load is in flight); a cold request arriving mid-batch
has its load started then, and is served next, alone and before younger requests.
"""
from __future__ import annotations

import threading
import time
import urllib.request

import numpy as np
import pytest
import torch

from toolbox.safetensors_io import parse_file, save_file
from server.scheduling.batcher import Batcher
from server.engine.engine import Engine
from server.wire.sessions import SessionTable
from server.store.store import AdapterStore, safetensors_indexer, safetensors_loader
from bench.testkit import make_adapter_files, make_base
from server.scheduling.waiting import WaitRoom
from tail_client.client import PolicyError
from tail_client.protocol import ActReply, ErrorReply, decode, encode
from tail_client.zenoh_config import free_port
from tests.server_fixtures import FakeQuery, request, served_folder

N_FILES = 300
BUDGET = 4


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleet")
    folder = root / "adapters"
    folder.mkdir()
    model, fp = make_base(root / "base.safetensors")
    ids = make_adapter_files(folder, model, fp, N_FILES)
    spare = root / "spare"
    spare.mkdir()
    make_adapter_files(spare, model, fp, 1, mix=(("lora", 1.0),), prefix="fresh", seed=7)
    tensors, meta = parse_file((folder / "ad0.safetensors").read_bytes(), "ad0.safetensors")
    name = next(k for k in sorted(tensors) if ".lora." in k)
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] = float("nan")
    save_file(spare / "nan.safetensors", tensors, meta)
    metrics_port = free_port()
    with served_folder(root / "base.safetensors", folder, root / "serve.log", replica_id="fleet", wait_s=90,
                       extra=["--max-adapters", str(BUDGET), "--pin", "ad1", "--poll-ms", "100",
                              "--metrics-port", str(metrics_port)]) as served:
        yield {"root": root, "folder": folder, "spare": spare, "ids": ids, "client": served.client,
               "proc": served.proc, "events": served.events, "model": model, "fp": fp,
               "metrics_port": metrics_port}


class Stepper(threading.Thread):
    """Episodes of 10 steps on one adapter until stopped; keeps latencies and failures."""

    def __init__(self, client, adapter: str):
        super().__init__(daemon=True)
        self.client, self.adapter, self.rng = client, adapter, np.random.default_rng(3)
        self.stop, self.latencies, self.failures = threading.Event(), [], []

    def run(self):
        episode = 0
        while not self.stop.is_set():
            for step in range(10):
                start = time.perf_counter()
                try:
                    self.client.act(request(self.adapter, f"{self.adapter}-ep{episode}", step, self.rng))
                    self.latencies.append(time.perf_counter() - start)
                except PolicyError as exc:
                    self.failures.append(str(exc))
            episode += 1


def test_listing_pages_every_file_indexed_not_loaded(fleet):
    client = fleet["client"]
    rows, offset = [], 0
    while offset is not None:
        page = client.adapters(offset=offset, limit=128)
        assert len(page["adapters"]) <= 128 and page["total"] == N_FILES + 1     # + base
        rows += page["adapters"]
        offset = page["next_offset"]
    listed = {r["id"]: r for r in rows}
    assert set(fleet["ids"]) <= set(listed) and len(rows) == N_FILES + 1
    assert {r["version"] for r in rows} == {1}
    kinds = [tuple(listed[i]["kinds"]) for i in fleet["ids"]]
    assert {("lora",), ("bottleneck",), ("prefix",)} == set(kinds)
    assert all(listed[i]["size_bytes"] > 0 for i in fleet["ids"])
    assert listed["ad1"]["resident"] and listed["ad1"]["pinned"]              # --pin: loaded at start
    assert sum(1 for i in fleet["ids"] if listed[i]["resident"]) == 1         # nothing else read yet
    assert client.all_adapters() == rows
    # tail-sim's check reads every page: an adapter listed on the third page is found
    from sim_client.cli import _served_entry, served_listing
    last = fleet["ids"][-1]
    entry, problem = _served_entry(served_listing(client, page_rows=128), last)
    assert problem == "" and entry["id"] == last
    assert "and 291 more" in _served_entry(served_listing(client, page_rows=128), "nope")[1]


def test_cold_loads_beside_a_stepping_client_and_a_bad_file_rejected_at_drop(fleet):
    client, folder, events = fleet["client"], fleet["folder"], fleet["events"]
    rng = np.random.default_rng(0)
    hot = Stepper(client, "ad0")
    hot.start()
    time.sleep(0.5)
    cold = fleet["ids"][10:50]
    cold_ms = []
    for i, adapter in enumerate(cold):        # never used before: each one a cold load
        start = time.perf_counter()
        reply = client.act(request(adapter, f"cold{i}", 0, rng))
        cold_ms.append((time.perf_counter() - start) * 1000)
        assert reply.adapter_id == adapter and reply.adapter_version == 1
        assert reply.batch_size == 1          # served alone once loaded, not in the stepping client's next batch
        assert client.act(request(adapter, f"cold{i}", 1, rng)).adapter_id == adapter

    seen = len(events)
    dropped = time.monotonic()
    (folder / "nan.safetensors.tmp").write_bytes((fleet["spare"] / "nan.safetensors").read_bytes())
    (folder / "nan.safetensors.tmp").rename(folder / "nan.safetensors")
    (folder / "fresh.safetensors.tmp").write_bytes((fleet["spare"] / "fresh0.safetensors").read_bytes())
    (folder / "fresh.safetensors.tmp").rename(folder / "fresh.safetensors")
    rejected = None
    while rejected is None and time.monotonic() - dropped < 10:
        rejected = next((e for e in events[seen:] if e["event"] == "rejected" and e["adapter_id"] == "nan"), None)
        time.sleep(0.02)
    assert rejected is not None and "NaN" in rejected["reason"], events[seen:]
    with pytest.raises(PolicyError) as info:
        client.act(request("nan", "nan-probe", 0, rng))
    assert info.value.code == "adapter_invalid"
    deadline = time.monotonic() + 10
    while not any(e["event"] == "loaded" and e["adapter_id"] == "fresh" for e in events[seen:]):
        assert time.monotonic() < deadline, events[seen:]
        time.sleep(0.02)
    assert client.act(request("fresh", "fresh-probe", 0, rng)).adapter_id == "fresh"
    hot.stop.set()
    hot.join(timeout=30)

    print(f"\n{N_FILES} files, budget {BUDGET}: cold first request p50 {np.median(cold_ms):.1f} ms, "
          f"max {max(cold_ms):.1f} ms; the stepping client: {len(hot.latencies)} ok, "
          f"p50 {1000 * np.median(hot.latencies):.1f} ms, rejected {1000 * (time.monotonic() - dropped):.0f} ms "
          f"after the drop (upper bound)")
    assert not hot.failures and len(hot.latencies) > 20, hot.failures[:3]
    health = client.health()
    assert health["adapters_resident"] <= BUDGET + 1                          # + base
    assert health["adapter_loads"] >= len(cold) and health["adapter_evictions"] >= len(cold) - BUDGET
    metrics = client.metrics()
    per = metrics["adapters"]
    assert per["ad0"]["requests"] == len(hot.latencies) and per["ad0"]["p99_ms"] is not None
    assert all(per[a]["requests"] == 2 and per[a]["loads"] >= 1 for a in cold)
    assert per["ad1"]["resident"] and per["ad1"]["evictions"] == 0           # pinned
    assert sum(per[a]["evictions"] for a in per) == metrics["totals"]["evictions"] > 0
    with urllib.request.urlopen(f"http://127.0.0.1:{fleet['metrics_port']}/metrics", timeout=10) as page:
        text = page.read().decode()
    served = [line for line in text.splitlines()
              if line.startswith("tail_adapter_requests_total{") and 'adapter="ad0"' in line]
    assert len(served) == 1 and 'replica="fleet"' in served[0]
    assert float(served[0].split()[-1]) >= len(hot.latencies)
    assert "Traceback" not in fleet["proc"].log()


def _in_process(tmp_path, files: int, resident: str, **batcher_args) -> tuple[AdapterStore, Batcher]:
    """`files` LoRA files indexed (ad0, ad1, ...), `resident` loaded, and a batcher over
    them; the store's loader thread started (stop it)."""
    model, fp = make_base(tmp_path / "base.safetensors")
    folder = tmp_path / "adapters"
    folder.mkdir()
    make_adapter_files(folder, model, fp, files, mix=(("lora", 1.0),))
    store = AdapterStore(folder, safetensors_loader(fp, torch.float32, model.cfg), fp,
                         indexer=safetensors_indexer(fp, model.cfg))
    store.initial_scan()
    store.load(resident)
    batcher = Batcher(Engine(model, torch.float32), store, SessionTable(context=model.cfg.context), "t",
                      **batcher_args)
    store.start()
    return store, batcher


def test_waiting_for_loads_is_bounded_in_number_and_time(tmp_path):
    """The loader held up: the first request waits on past --load-timeout-ms while its load is
    in flight, and is answered adapter_loading, with when to retry, at twice that; the one
    past the room's bound is refused at once (overloaded); a resident adapter is served."""
    store, batcher = _in_process(tmp_path, 3, "ad2", waiting=WaitRoom(max_waiting=1, timeout_s=1.0))
    rng = np.random.default_rng(0)
    queries = [FakeQuery(encode(request(a, f"s{a}", 0, rng))) for a in ("ad0", "ad1", "ad2")]
    with store._load_lock:                   # a load that takes long (a slow disk, say)
        start = time.perf_counter()
        for q in queries:
            batcher.submit(q)
        # ad0 waits from its intake on (its load queued then); ad1 finds the room full
        assert len(batcher.waiting) == 1 and [p.request.adapter_id for p in batcher.queue] == ["ad1", "ad2"]
        batcher._process([batcher.queue.popleft() for _ in range(2)])
        time.sleep(max(0.0, start + 1.3 - time.perf_counter()))
        assert store.loading_now() == "ad0"
        batcher._expire_waiting()
        assert queries[0].data is None and len(batcher.waiting) == 1     # in flight: it waits on
        time.sleep(max(0.0, start + 2.1 - time.perf_counter()))
        batcher._expire_waiting()
    store.stop()
    replies = [decode(q.data, (ActReply, ErrorReply)) for q in queries]
    assert [getattr(r, "code", "ok") for r in replies] == ["adapter_loading", "overloaded", "ok"]
    assert "ad0" in replies[0].message and "2000 ms" in replies[0].message and replies[0].retry_after_ms >= 50
    assert "--max-load-waiters" in replies[1].message


class _Channel:
    """Stands in for a queryable's FIFO channel: try_recv() -> the next query or None."""

    def __init__(self):
        self.queries: list = []

    def try_recv(self):
        return self.queries.pop(0) if self.queries else None


def test_a_cold_request_arriving_mid_batch_starts_its_load_then_and_is_served_next_alone(tmp_path):
    """A request for a non-resident adapter that arrives while a batch computes is taken in
    between that batch's stages, its load queued at once; once loaded it is served before
    the queued requests of resident adapters, in a batch of its own."""
    store, batcher = _in_process(tmp_path, 3, "ad2")
    channel = _Channel()
    batcher.attach([channel])
    rng = np.random.default_rng(0)
    try:
        warm = [FakeQuery(encode(request("ad2", "warm", step, rng))) for step in range(2)]
        cold = FakeQuery(encode(request("ad0", "cold", 0, rng)))
        stages = []
        inner = batcher.engine.between_stages
        batcher.engine.between_stages = lambda: (stages.append(len(stages)), inner())
        with store._load_lock:                    # the load cannot finish while the batch runs
            batcher.submit(warm[0])
            channel.queries.append(cold)           # arrives once the batch has started
            batcher._process(batcher._collect(wait_s=0.0))
            assert stages and warm[0].data is not None and cold.data is None
            assert len(batcher.waiting) == 1 and store.loads.queued() == 1   # parked, its load queued
        batcher.submit(warm[1])                    # a resident adapter's next step, queued first
        assert batcher.waiting.woken.wait(10)
        first = batcher._collect(wait_s=0.0)
        assert [p.request.adapter_id for p in first] == ["ad0"]
        batcher._process(first)
        reply = decode(cold.data, (ActReply, ErrorReply))
        assert isinstance(reply, ActReply) and reply.batch_size == 1 and reply.queue_ms > 0
        assert [p.request.adapter_id for p in batcher._collect(wait_s=0.0)] == ["ad2"]
    finally:
        store.stop()


def test_a_batch_of_younger_requests_waits_briefly_for_the_load_of_an_older_one(tmp_path):
    """The oldest request waits for the load in flight: the loop gives that load up to
    --max-wait-ms before starting a batch of requests that arrived after it."""
    store, batcher = _in_process(tmp_path, 2, "ad1", max_wait_ms=2000)
    rng = np.random.default_rng(0)
    try:
        cold = FakeQuery(encode(request("ad0", "cold", 0, rng)))
        warm = FakeQuery(encode(request("ad1", "warm", 0, rng)))
        store._load_lock.acquire()             # the load is in flight, and slow
        batcher.submit(cold)
        batcher.submit(warm)
        deadline = time.monotonic() + 10
        while store.loading_now() != "ad0" and time.monotonic() < deadline:
            time.sleep(0.001)
        threading.Timer(0.05, store._load_lock.release).start()
        start = time.perf_counter()
        first = batcher._collect(wait_s=0.0)
        waited = time.perf_counter() - start
        assert [p.request.adapter_id for p in first] == ["ad0"] and 0.04 < waited < 1.5
        batcher._process(first)
        assert [p.request.adapter_id for p in batcher._collect(wait_s=0.0)] == ["ad1"]
    finally:
        store.stop()
