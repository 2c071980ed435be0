"""Adapter files overwritten in place while the real watcher scans them, and junk read header first.

A writer that overwrites a file in place (no rename) in chunks, pausing longer than the
settle interval, leaves torn files (half new bytes, half old) that look settled. None may
ever be published: a file from save_adapter carries a content digest that a torn one
never matches; one without a digest is read only after it has held still for the
store's unsigned interval. Real files, the real watcher thread, the real loader.
"""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest
import torch

from adapters.file import DIGEST_KEY, load_adapter
from toolbox.safetensors_io import save_file
from server.store import folder as folder_io
from server.store.store import AdapterStore, file_fingerprint, safetensors_indexer, safetensors_loader
from bench.testkit import make_adapter, make_base
from tests.server_fixtures import overwrite_in_place

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("torn")
    model, fp = make_base(root / "base.safetensors")
    make_adapter(root / "v1.safetensors", model, fp, "lora", seed=1)
    make_adapter(root / "v2.safetensors", model, fp, "lora", seed=2)
    return {"root": root, "model": model, "fp": fp}


def _store(setup, folder: Path, **kw) -> tuple[AdapterStore, list[dict]]:
    events: list[dict] = []
    store = AdapterStore(folder, safetensors_loader(setup["fp"], torch.float32, setup["model"].cfg), setup["fp"],
                         on_event=events.append, indexer=safetensors_indexer(setup["fp"], setup["model"].cfg), **kw)
    return store, events


def _unsigned(path: Path, out: Path) -> bytes:
    tensors, meta = load_adapter(path)
    save_file(out, tensors, {k: v for k, v in meta.items() if k != DIGEST_KEY})
    return out.read_bytes()


def _watch_overwrite(setup, tmp_path, old: bytes, new: bytes, **kw) -> tuple[list[dict], set[str]]:
    """Serve `old` as c, overwrite it in place with `new` while a reader resolves c every
    20 ms; -> (events, fingerprints of every version the reader was handed)."""
    assert len(old) == len(new) and old != new
    (tmp_path / "c.safetensors").write_bytes(old)
    store, events = _store(setup, tmp_path, **kw)
    assert store.initial_scan() == ["c"]
    assert store.resolve("c").fingerprint == file_fingerprint(old)   # v1 resident before the write starts
    seen, stop = set(), threading.Event()

    def reader():
        while not stop.is_set():
            try:
                seen.add(store.resolve("c").fingerprint)
            except Exception as exc:   # noqa: BLE001 (the assertion below shows it)
                seen.add(f"failed: {exc}")
            time.sleep(0.02)

    store.start()
    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    try:
        overwrite_in_place(tmp_path / "c.safetensors", new, chunks=6, pause_s=0.6)
        deadline = time.monotonic() + 10
        while store.resolve("c").fingerprint != file_fingerprint(new) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        thread.join(timeout=5)
        store.stop()
    return events, seen


def _published(events) -> list[str]:
    return [e["fingerprint"] for e in events if e.get("adapter_id") == "c" and e["event"] in ("loaded", "replaced")]


def test_slow_in_place_overwrite_of_a_signed_file_never_publishes_a_torn_version(setup, tmp_path):
    old, new = (setup["root"] / "v1.safetensors").read_bytes(), (setup["root"] / "v2.safetensors").read_bytes()
    events, seen = _watch_overwrite(setup, tmp_path, old, new)
    whole = {file_fingerprint(old), file_fingerprint(new)}
    published = _published(events)
    assert seen <= whole, seen - whole                          # no request was handed a torn version
    assert published and set(published) <= whole and published[-1] == file_fingerprint(new), published
    for e in events:                                            # torn states were refused, v1 serving meanwhile
        if e["event"] == "rejected":
            assert "content does not match" in e["reason"] and e["serving_version"] is not None, e


def test_slow_in_place_overwrite_of_an_unsigned_file_waits_until_still(setup, tmp_path):
    old = _unsigned(setup["root"] / "v1.safetensors", tmp_path / "u1.bin")
    new = _unsigned(setup["root"] / "v2.safetensors", tmp_path / "u2.bin")
    start = time.monotonic()
    events, seen = _watch_overwrite(setup, tmp_path, old, new, unsigned_settle_s=1.5)
    whole = {file_fingerprint(old), file_fingerprint(new)}
    assert seen <= whole and set(_published(events)) <= whole, (seen, events)
    assert _published(events)[-1] == file_fingerprint(new)
    assert not [e for e in events if e["event"] == "rejected"]   # a write in progress is not "broken"
    assert time.monotonic() - start >= 6 * 0.6 + 1.5 - 0.7      # served only once it held still


def test_junk_under_the_cap_is_refused_from_its_header(setup, tmp_path, monkeypatch):
    """A 250 MB file of junk (sparse) dropped in: refused from its first bytes, never read whole."""
    store, events = _store(setup, tmp_path, settle_s=0.0)
    store.initial_scan()
    whole_reads = []
    real = folder_io.read_regular
    monkeypatch.setattr(folder_io, "read_regular", lambda path, *a, **k: whole_reads.append(path.name) or real(path, *a, **k))
    junk = tmp_path / "junk.safetensors"
    with open(junk, "wb") as f:
        f.write(b"\xff" * 64)
        f.truncate(250 << 20)
    (tmp_path / "huge_header.safetensors").write_bytes((64 << 20).to_bytes(8, "little") + b"{" + b" " * 100)
    start = time.monotonic()
    store.poll_once()
    store.poll_once()    # settled: reported now
    took = time.monotonic() - start
    reasons = {e["adapter_id"]: e["reason"] for e in events if e["event"] == "rejected"}
    assert "not a safetensors file" in reasons["junk"], reasons
    assert "truncated" in reasons["huge_header"] or "over 16 MiB" in reasons["huge_header"], reasons
    assert not whole_reads and took < 1.0, (whole_reads, took)
    os.rename(setup["root"] / "v1.safetensors", tmp_path / "good.safetensors")   # a good file still loads
    try:
        store.poll_once()
        assert store.resolve("good").version == 1 and whole_reads == ["good.safetensors"]
    finally:
        os.rename(tmp_path / "good.safetensors", setup["root"] / "v1.safetensors")
