"""Adapter store, sessions and engine in-process (real files, real model; no Zenoh)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from server.engine.engine import Engine, Work
from server.engine.naive import NaiveEngine
from server.wire.sessions import Frame, SessionTable, StepError, TaskCache
from server.store.store import BASE_ID, AdapterRejected, AdapterStore, UnknownAdapter, safetensors_loader
from toolbox.files import atomic_copy
from bench.testkit import make_adapter, make_base


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    model, fp = make_base(root / "base.safetensors")
    spare = root / "spare"
    spare.mkdir()
    for i, method in enumerate(["lora", "prefix", "bottleneck", "roboadapter", "lora+prefix+bottleneck"]):
        make_adapter(spare / f"{method.replace('+', '_')}.safetensors", model, fp, method, seed=i + 1)
    return {"root": root, "model": model, "fp": fp, "spare": spare}


def _store(setup, folder: Path, **kw) -> tuple[AdapterStore, list[dict]]:
    events: list[dict] = []
    kw.setdefault("settle_s", 0.0)   # a changed file settles on the scan after the one that saw it
    store = AdapterStore(folder, safetensors_loader(setup["fp"], torch.float32, setup["model"].cfg), setup["fp"],
                         on_event=events.append, **kw)
    return store, events


def _scan(store: AdapterStore, times: int = 2) -> None:
    for _ in range(times):
        store.poll_once()


def test_lazy_load_versions_rejections_removal(setup, tmp_path):
    spare = setup["spare"]
    atomic_copy(spare / "lora.safetensors", tmp_path / "a.safetensors")
    (tmp_path / "b.safetensors.tmp").write_bytes(b"ignored: not a .safetensors name")
    store, events = _store(setup, tmp_path)
    assert store.initial_scan() == ["a"]
    assert not events                                 # nothing loaded before the first request
    entry = store.resolve("a")
    assert (entry.version, entry.kinds, entry.requests) == (1, ["lora"], 1) and entry.weights is not None
    assert store.resolve(BASE_ID).weights is None
    with pytest.raises(UnknownAdapter, match="unknown adapter 'zz'"):
        store.resolve("zz")

    atomic_copy(spare / "prefix.safetensors", tmp_path / "a.safetensors")
    _scan(store)
    assert store.resolve("a").version == 2 and events[-1]["event"] == "replaced"
    held = store.resolve("a")                         # an in-flight request's view

    (tmp_path / "a.safetensors").write_bytes(b"\x08" + b"\0" * 20)
    _scan(store)
    assert events[-1]["event"] == "rejected" and events[-1]["serving_version"] == 2
    assert store.resolve("a").version == 2 and held.weights is not None

    atomic_copy(spare / "lora.safetensors", tmp_path / "a.safetensors")
    _scan(store)
    assert store.resolve("a").version == 3 and held.version == 2   # versions never go backwards

    (tmp_path / "a.safetensors").unlink()
    _scan(store)
    assert events[-1]["event"] == "removed"
    with pytest.raises(UnknownAdapter):
        store.resolve("a")


def test_bad_file_without_good_version_and_reserved_base(setup, tmp_path):
    (tmp_path / "broken.safetensors").write_bytes(b"garbage")
    store, events = _store(setup, tmp_path)
    store.initial_scan()
    with pytest.raises(AdapterRejected, match="broken"):
        store.resolve("broken")
    with pytest.raises(AdapterRejected, match="no valid file"):
        store.resolve("broken")                       # remembered, not re-read per request
    atomic_copy(setup["spare"] / "lora.safetensors", tmp_path / "base.safetensors")
    _scan(store)
    assert any(e["event"] == "rejected" and "reserved" in e["reason"] for e in events)
    assert store.resolve(BASE_ID).weights is None


def test_lru_caps_by_count_and_bytes(setup, tmp_path):
    for name in ("lora", "prefix", "bottleneck"):
        atomic_copy(setup["spare"] / f"{name}.safetensors", tmp_path / f"{name}.safetensors")
    store, events = _store(setup, tmp_path, max_adapters=2)
    store.initial_scan()
    for name in ("lora", "prefix", "bottleneck"):
        store.resolve(name)
    assert [e["adapter_id"] for e in events if e["event"] == "evicted"] == ["lora"]
    assert store.residency.resident_count() == 3                # two adapters + base
    assert store.resolve("lora").version == 1         # reloads on demand, same version
    one = store.resolve("lora").weight_bytes
    store.residency.max_bytes = int(one * 1.5)
    store.resolve("prefix")
    assert store.residency.resident_count() == 2


def _frames(rng, n):
    return [Frame(rng.integers(0, 256, (2, 128, 128, 3), dtype=np.uint8),
                  rng.standard_normal(9).astype(np.float32)) for _ in range(n)]


def test_engine_mixed_batch_equals_one_by_one_and_reencode(setup, tmp_path):
    for path in setup["spare"].iterdir():
        atomic_copy(path, tmp_path / path.name)
    store, _ = _store(setup, tmp_path)
    ids = store.initial_scan() + [BASE_ID]
    entries = [store.resolve(i) for i in ids]
    engine, rng = Engine(setup["model"]), np.random.default_rng(0)
    works = []
    for i, entry in enumerate(entries * 2):
        kept = _frames(rng, i % 8)
        works.append(Work(entry, f"s{i}", len(kept), "put the bowl on the plate", _frames(rng, 1)[0], kept, None))
    together = engine.run(works)
    alone = [engine.run([w])[0] for w in works]
    assert max(float(np.abs(a.action - b.action).max()) for a, b in zip(together, alone)) <= 1e-5
    naive = [NaiveEngine(setup["model"]).run([w])[0] for w in works[:4]]
    assert max(float(np.abs(a.action - b.action).max()) for a, b in zip(naive, alone)) <= 1e-5

    # a step that reuses kept tokens equals one that re-encodes the kept frames
    w, r = works[5], together[5]
    nxt = _frames(rng, 1)[0]
    cached = engine.run([Work(w.entry, w.session_id, w.step + 1, w.instruction, nxt, r.frames[-7:], r.tokens[-7:])])
    fresh = engine.run([Work(w.entry, w.session_id, w.step + 1, w.instruction, nxt, r.frames[-7:], None)])
    assert float(np.abs(cached[0].action - fresh[0].action).max()) <= 1e-5


def test_session_rules_and_version_change():
    table = SessionTable(context=8, ttl_s=10)
    key1, key2 = ("a", 1, "x"), ("a", 2, "x")
    assert table.check("s", 0, False) is None
    with pytest.raises(StepError, match="unknown at step 3"):
        table.check("s", 3, False)
    frames = [Frame(np.zeros((2, 4, 4, 3), np.uint8), np.zeros(9, np.float32)) for _ in range(10)]
    table.commit("s", 0, key1, list(range(10)), frames, now=0.0)
    session = table.check("s", 1, False)
    kept_frames, kept_tokens = table.history(session, key1)
    assert len(kept_frames) == 7 and kept_tokens == [3, 4, 5, 6, 7, 8, 9]
    assert table.history(session, key2)[1] is None            # other version: re-encode the frames
    assert table.check("s", 0, False) is None                  # step 0 always starts a new episode
    table.commit("s", 1, key1, [1], frames[:1], now=0.0)
    with pytest.raises(StepError, match="repeated"):
        table.check("s", 1, False)
    with pytest.raises(StepError, match="skips"):
        table.check("s", 3, False)
    assert table.check("s", 9, True) is None                   # reset starts afresh
    assert table.expire(now=100.0) == 1 and len(table) == 0
    cache = TaskCache(capacity=2)
    for k in ("a", "b", "c"):
        cache.put((k, 1, ""), k)
    assert cache.get(("a", 1, "")) is None and cache.get(("c", 1, "")) == "c"


def test_loads_at_drop_and_hot_swap_are_counted_and_latency_is_a_histogram(setup, tmp_path):
    import urllib.request

    from server.wire.metrics import AdapterMetrics, serve_prometheus
    from tail_client.zenoh_config import free_port

    store, _ = _store(setup, tmp_path)
    store.initial_scan()
    atomic_copy(setup["spare"] / "lora.safetensors", tmp_path / "a.safetensors")      # dropped in: loaded
    _scan(store)
    atomic_copy(setup["spare"] / "prefix.safetensors", tmp_path / "a.safetensors")    # hot swap: loaded again
    _scan(store)
    metrics = AdapterMetrics(store)
    for ms in (0.5, 3.0, 3.0, 40.0, 9000.0):
        metrics.record("a", ms)
    assert metrics.snapshot()["adapters"]["a"]["loads"] == 2 and store.residency.loads == 2
    port = free_port()
    server = serve_prometheus(metrics, port, "r0")
    try:
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    finally:
        server.shutdown()
    lines = {line.rsplit(" ", 1)[0]: float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
             if line and not line.startswith("#")}
    assert lines['tail_adapter_loads_total{adapter="a",replica="r0"}'] == 2
    bucket = 'tail_adapter_latency_ms_bucket{adapter="a",le="%s",replica="r0"}'
    assert [lines[bucket % le] for le in ("1.0", "5.0", "50.0", "5000.0", "+Inf")] == [1, 3, 4, 4, 5]
    assert lines['tail_adapter_latency_ms_count{adapter="a",replica="r0"}'] == 5
    assert lines['tail_adapter_latency_ms_sum{adapter="a",replica="r0"}'] == pytest.approx(9046.5)
