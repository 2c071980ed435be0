"""Resident adapter tensors live once: in the engine's pool, the store holding views of it.

In process (real files, real model, no Zenoh): mixed batches over more adapters than the
budget holds, as the batcher runs them (resolve, let evicted slots go, compute). Every
resident version's tensors must be views of a pool slot, the budget must count the slot
bytes, and every action must equal that of a store that keeps its own loaded copies.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from server.engine.engine import Engine, Work
from server.wire.sessions import Frame
from server.store.store import BASE_ID, AdapterStore, safetensors_loader
from bench.testkit import make_adapter_files, make_base


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("residency")
    folder = root / "adapters"
    folder.mkdir()
    model, fp = make_base(root / "base.safetensors")
    ids = make_adapter_files(folder, model, fp, 12)      # lora, bottleneck and prefix files
    return {"folder": folder, "model": model, "fp": fp, "ids": ids}


def _wired(setup, **kw) -> tuple[AdapterStore, Engine, list[dict]]:
    events: list[dict] = []
    store = AdapterStore(setup["folder"], safetensors_loader(setup["fp"], torch.float32, setup["model"].cfg),
                         setup["fp"], on_event=events.append, **kw)
    store.initial_scan()
    engine = Engine(setup["model"], residency=store.residency)
    return store, engine, events


def _batch(store: AdapterStore, engine: Engine, picks: list[str], frames: list[Frame]) -> np.ndarray:
    entries = [store.resolve(a) for a in picks]   # (what they unloaded leaves the engine at run)
    works = [Work(e, f"s{i}", 0, "pick up the bowl", f, [], []) for i, (e, f) in enumerate(zip(entries, frames))]
    order = sorted(range(len(works)), key=lambda i: (works[i].entry.adapter_id, works[i].entry.version))
    out = engine.run([works[i] for i in order])
    actions = np.zeros((len(works), 7), dtype=np.float32)
    for j, i in enumerate(order):
        actions[i] = out[j].action
    return actions


def _pool_storages(engine: Engine) -> set[int]:
    pool = engine.forms.pool
    tensors = list(pool.stacked.tensors.values()) + [t for f in pool.stacked._qkv.values() if f for t in f]
    return {t.untyped_storage().data_ptr() for t in tensors}


def test_resident_tensors_live_once_in_the_pool(setup):
    store, engine, events = _wired(setup, max_adapters=4)
    reference, _, _ = _wired(setup, max_adapters=16)
    ref_engine = Engine(setup["model"], pool_capacity=16)   # no residency: the store keeps its own loaded copies
    rng, ids = np.random.default_rng(0), setup["ids"]
    for b in range(10):
        picks = [ids[int(i)] for i in rng.choice(len(ids), 6)] + [BASE_ID]
        frames = [Frame(rng.integers(0, 256, (2, 128, 128, 3), dtype=np.uint8),
                        rng.standard_normal(9).astype(np.float32)) for _ in picks]
        got, want = _batch(store, engine, picks, frames), _batch(reference, ref_engine, picks, frames)
        assert float(np.abs(got - want).max()) <= 1e-5, f"batch {b}"
        pool_storages, slot = _pool_storages(engine), engine.forms.pool.slot_nbytes()
        resident = [e for e in store._entries.values() if e.weights is not None]
        assert len(resident) <= 4
        for e in resident:                     # views of the pool, nothing of their own
            if (e.adapter_id, e.version) in engine.forms.pool:
                assert e.weights.pool_slot[0] is engine.forms.pool and e.weight_bytes == slot
                assert {t.untyped_storage().data_ptr() for t in e.weights.tensors.values()} <= pool_storages
        assert store.residency.resident_bytes() == sum(e.weight_bytes for e in resident) <= store.residency.max_bytes
    assert store.residency.evictions > 0 and store.residency.loads > 4
    assert store.residency.evictions == sum(1 for e in events if e["event"] == "evicted")


def test_a_pinned_version_keeps_its_tensors_when_the_pool_reuses_its_slot(setup):
    ids = setup["ids"]
    store, engine, _ = _wired(setup, max_adapters=3, pins=(ids[0],))
    store.load(ids[0])
    frames = [Frame(np.zeros((2, 128, 128, 3), np.uint8), np.zeros(9, np.float32)) for _ in range(2)]
    first = _batch(store, engine, [ids[0], ids[1]], frames)
    assert store.resolve(ids[0]).weights.pool_slot[0] is engine.forms.pool
    store.residency.unload(ids[0], store.resolve(ids[0]).version)   # as the pool does before reusing the slot
    kept = store.resolve(ids[0])
    assert kept.resident and not hasattr(kept.weights, "pool_slot")
    assert float(np.abs(_batch(store, engine, [ids[0], ids[1]], frames) - first).max()) <= 1e-5
