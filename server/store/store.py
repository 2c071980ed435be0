"""The adapter store: a watched folder of `.safetensors` files, versioned and hot-swapped.

- The folder is scanned by server.store.watcher (what counts as an adapter file, when a changed
  file has settled, start-up indexing); residency (which versions keep their tensors and in
  which form, the LRU under the budget, the hand-over to the engine's pool) is
  server.store.residency, given this store's table at construction. This module holds the versions.
- A new or changed file's header is read and checked first (a large junk file is refused
  without being read whole); then its bytes are read once, hashed and parsed from that one
  read, which must match the scan's stat. A file written by save_adapter carries a digest
  of its content, checked there: a torn file is never published. One without a digest that
  changed in place waits longer (server.store.watcher) before it is read.
- A new or replaced file is validated against the served base (the adapter file loader's
  checks: format, fingerprint, the served config and shapes, finite values) and published
  as the next version of its id by swapping one dict entry under a lock. A request
  resolves its entry once, at the start of its batch, so in-flight requests finish on the
  version they started with.
- A bad file is rejected with its reason (event + log line) and the previous version,
  if any, keeps serving. A version that fails at compute time is quarantined: its previous
  version's weights are published again, as a new version (while they are still
  resident). A removed file stops serving; versions never go backwards.
- `base` is reserved: the base model with its own fusion and head, no adapter.
- Files present at start-up are indexed, not loaded: their header and metadata are read
  and checked (server.index) and each is listed as version 1, not resident. Tensors load
  on first request, on the loader's threads (server.store.loader) when tail-serve asks through
  `resolve_resident`, or on the calling thread through `resolve`. The watcher's loads run
  there too, behind the loads requests wait for. A file's bytes are read outside the section
  that parses and publishes one file at a time, so a slow read delays only its own load.
  A file dropped in later is validated whole at once (values too) and stays resident only if it replaces a
  resident version, is pinned, or fits the budget without unloading another.
"""
from __future__ import annotations

import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

from server.store import folder as folder_io
from server.store.adapter_files import (AdapterRejected, Indexer, LoadedFile, Loader,  # noqa: F401 (importers use store)
                                  Unsigned, safetensors_indexer, safetensors_loader)
from server.store.entries import (BASE_ID, AdapterEntry, LoadQueueFull, UnknownAdapter,  # noqa: F401 (importers use store)
                            file_fingerprint, one_line)
from server.store.loader import LoaderThread
from server.store.residency import Residency
from server.store.watcher import FolderWatcher

SUFFIX = folder_io.SUFFIX


class AdapterStore:
    def __init__(self, folder: Path, loader: Loader, base_fingerprint: str,
                 on_event: Callable[[dict], None] = lambda e: None, max_adapters: int = 64,
                 max_bytes: int = 2 << 30, poll_s: float = 0.15, max_file_bytes: int = 256 << 20,
                 settle_s: float | None = None, indexer: Indexer | None = None, pins: tuple[str, ...] = (),
                 max_load_queue: int = 256, unsigned_settle_s: float | None = None):
        self.folder = Path(folder)
        self.loader = loader
        self.base_fingerprint = base_fingerprint
        self.on_event = on_event
        self.max_file_bytes = max_file_bytes
        self._lock = threading.RLock()          # guards _entries, _broken, _previous, residency
        self._load_lock = threading.Lock()      # one file parsed and published at a time (reads are outside it)
        self._entries: dict[str, AdapterEntry] = {
            BASE_ID: AdapterEntry(BASE_ID, 1, base_fingerprint[:16], [], 0, loaded_at=time.time())}
        self._broken: dict[str, str] = {}       # id -> why its file (with no good version) was rejected
        self._last_version: dict[str, int] = {}
        self._previous: dict[str, AdapterEntry] = {}   # the version each current one replaced
        self.rejections = 0
        self.indexer = indexer
        # what is resident, in which form, and what is evicted: the residency decides, on this table
        self.residency = Residency(max_adapters, max_bytes, pins, self._entries, self._previous, self._lock,
                                   on_event)
        self.watcher = FolderWatcher(self, poll_s, 2 * poll_s if settle_s is None else settle_s,
                                     FolderWatcher.UNSIGNED_SETTLE_S if unsigned_settle_s is None else unsigned_settle_s)
        self.on_loaded: Callable[[str], None] = lambda adapter_id: None   # a load finished (or failed)
        self.prepare: Callable[[AdapterEntry], None] | None = None       # run on a loaded version before it serves
        # the loads, requests' first (what is queued and in flight, each load's timings: callers read store.loads)
        self.loads = LoaderThread(self._background_load, lambda a: self.on_loaded(a), max_queue=max_load_queue)

    # ---------------------------------------------------------------- the folder (server.store.watcher)
    def initial_scan(self) -> list[str]:
        """Index the files already there (header and metadata checked, no tensor read);
        -> the ids indexed. With no indexer, each is only registered."""
        return self.watcher.initial_scan()

    def poll_once(self) -> None:
        self.watcher.poll_once()

    def start(self) -> None:
        self.watcher.start()
        self.loads.start()

    def stop(self) -> None:
        self.watcher.stop()
        self.loads.stop()

    def index(self, adapter_id: str, path: Path, key: tuple) -> None:
        """List a file found at start-up as version 1, not resident, from its header alone
        (raises AdapterRejected, Changed)."""
        if self.indexer is None:
            meta, size = {}, key[1]
        else:
            try:
                meta, size = self.indexer(path, self.max_file_bytes, key)
            except folder_io.Unreadable as exc:
                raise AdapterRejected(str(exc)) from None
        with self._lock:
            self._entries[adapter_id] = AdapterEntry(adapter_id, self._next_version(adapter_id), "",
                                                     list(meta.get("kinds", [])), size, path, meta=meta, file_key=key)
            self.residency.track(adapter_id)

    # ---------------------------------------------------------------- loading and publishing
    def load_and_publish(self, adapter_id: str, path: Path, quiet: bool = False,
                          expect_key: tuple | None = None, unsigned_ok: bool = True) -> AdapterEntry:
        """A new or changed file: header checked, then read once, validated whole, published;
        quiet: a failure raises without a rejection event; not unsigned_ok: a file without a
        content digest raises Unsigned. It stays resident if it replaces a resident version,
        is pinned, or fits the budget as it is (a new file does not unload one in use)."""
        start = time.perf_counter()
        try:
            data, key = self._read(path, expect_key, header=True)   # (a slow read holds up no other load)
            with self._load_lock:
                loaded = self.loader(path, data)
                if not (unsigned_ok or loaded.signed):
                    raise Unsigned(path.name)
                entry, event, old = self._publish(adapter_id, path, data, key, loaded, start)
        except (FileNotFoundError, folder_io.Unreadable, AdapterRejected) as exc:
            reason = "file disappeared while loading" if isinstance(exc, FileNotFoundError) else str(exc)
            if quiet:
                raise AdapterRejected(reason) from None
            with self._lock:
                serving = self._entries.get(adapter_id)
                if serving is not None and serving.weights is None:
                    # not in memory, and its file is gone: that version has nothing left to serve
                    del self._entries[adapter_id]
            raise self.reject(adapter_id, path, reason) from None
        if event:
            self.on_event({"event": event, "adapter_id": adapter_id, "version": entry.version,
                           "fingerprint": entry.fingerprint, "kinds": entry.kinds, "load_ms": round(entry.load_ms, 1),
                           "previous_version": old.version if old else None, "resident": entry.resident})
        return entry

    def publish_scanned(self, adapter_id: str, path: Path, **options) -> AdapterEntry:
        """The watcher's load of a new or changed file (load_and_publish with `options`), run on
        the loader behind every request load waiting (server.store.loader)."""
        return self.loads.run_scan(adapter_id, lambda: self.load_and_publish(adapter_id, path, **options))

    def _read(self, path: Path, expect_key: tuple | None, header: bool) -> tuple[bytes, tuple]:
        """The file's bytes and stat key, read outside the one-load section; header: its header
        checked first (a large junk file is refused unread)."""
        now = folder_io.inspect(path, self.folder, self.max_file_bytes)   # what it is by now
        if now.problem:
            raise folder_io.Unreadable(now.problem)
        if header and self.indexer is not None:
            self.indexer(path, self.max_file_bytes, expect_key or now.key)
        return folder_io.read_regular(path, self.max_file_bytes, expect_key)

    def _publish(self, adapter_id: str, path: Path, data: bytes, key: tuple, loaded: LoadedFile,
                 start: float) -> tuple[AdapterEntry, str | None, AdapterEntry | None]:
        """A validated file becomes its id's next version (or touches it: same bytes); the one-load
        section held. -> (entry, its event or None, the entry it replaced)."""
        fingerprint = file_fingerprint(data)
        if self.residency.in_use(adapter_id):
            # a hot swap of a version in use: its first batches' work done here, not in them
            self._prepare(AdapterEntry(adapter_id, self._last_version.get(adapter_id, 0) + 1, fingerprint, [],
                                       len(data), path, loaded.weights, meta=loaded.meta))
        load_ms = (time.perf_counter() - start) * 1000
        with self._lock:
            old = self._entries.get(adapter_id)
            self._broken.pop(adapter_id, None)
            keep = self.residency.keeps(adapter_id, loaded.weight_bytes)
            weights = loaded.weights if keep else None
            if old is not None and old.fingerprint == fingerprint:
                entry = replace(old, weights=weights if weights is not None else old.weights, path=path,
                                loaded_at=time.time(), load_ms=load_ms, file_key=key)
                event = None  # same bytes, touched: same version
            else:
                entry = AdapterEntry(adapter_id, self._next_version(adapter_id), fingerprint,
                                     list(loaded.meta.get("kinds", [])), len(data), path, weights,
                                     loaded.weight_bytes, loaded.meta, time.time(), load_ms,
                                     old.requests if old else 0, time.monotonic(), key)
                event = "replaced" if old is not None else "loaded"
                if old is not None:
                    self._previous[adapter_id] = old
            self._entries[adapter_id] = entry
            self.residency.loaded(adapter_id)   # tensors read from the file: counted like an on-demand load
            self.residency.evict(adapter_id)
        return entry, event, old

    def load(self, adapter_id: str) -> AdapterEntry:
        """Make the current version of an indexed or unloaded adapter resident (the same
        version: its file must be the one it was indexed from). Raises UnknownAdapter,
        AdapterRejected (a bad file is rejected and its id stops serving)."""
        with self._lock:
            entry = self._entries.get(adapter_id)
            broken = self._broken.get(adapter_id)
        if entry is None:
            if broken is not None:
                raise AdapterRejected(f"adapter {adapter_id!r} has no valid file: {broken}")
            raise UnknownAdapter(f"unknown adapter {adapter_id!r}")
        if entry.resident:
            return entry
        start = time.perf_counter()
        try:
            data, _ = self._read(entry.path, entry.file_key, header=False)   # (a slow read holds up no other load)
        except (folder_io.Changed, FileNotFoundError):
            raise AdapterRejected(f"adapter {adapter_id!r}: its file changed while being read; "
                                  f"it is served once the new file settles") from None
        except folder_io.Unreadable as exc:
            raise self._drop_version(adapter_id, entry.version, entry.path, str(exc)) from None
        with self._load_lock:
            with self._lock:
                current = self._entries.get(adapter_id)
            if current is not None and current.version == entry.version and current.resident:
                return current    # loaded meanwhile, by another thread
            try:
                loaded = self.loader(entry.path, data)
            except AdapterRejected as exc:
                raise self._drop_version(adapter_id, entry.version, entry.path, str(exc)) from None
            fingerprint = file_fingerprint(data)
            self._prepare(replace(entry, weights=loaded.weights, meta=loaded.meta))
            load_ms = (time.perf_counter() - start) * 1000
            with self._lock:
                current = self._entries.get(adapter_id)
                if current is None or current.version != entry.version:
                    raise AdapterRejected(f"adapter {adapter_id!r} was replaced while loading; retry")
                first = not current.fingerprint
                current = self._entries[adapter_id] = replace(
                    current, weights=loaded.weights, weight_bytes=loaded.weight_bytes, fingerprint=fingerprint,
                    meta=loaded.meta, kinds=list(loaded.meta.get("kinds", [])), loaded_at=time.time(),
                    load_ms=load_ms, last_used=time.monotonic())
                self.residency.loaded(adapter_id)
                self.residency.evict(adapter_id)
        if first:
            self.on_event({"event": "loaded", "adapter_id": adapter_id, "version": current.version,
                           "fingerprint": fingerprint, "kinds": current.kinds, "load_ms": round(load_ms, 1),
                           "previous_version": None, "resident": True})
        return current

    def _prepare(self, entry: AdapterEntry) -> None:
        if self.prepare is not None:
            try:
                self.prepare(entry)
            except Exception as exc:  # serving does the same work on first use
                self.on_event({"event": "prepare_failed", "adapter_id": entry.adapter_id,
                               "reason": one_line(f"{type(exc).__name__}: {exc}")})

    def _background_load(self, adapter_id: str) -> bool:
        try:
            return self.load(adapter_id).resident
        except (AdapterRejected, UnknownAdapter):
            return False   # reported (rejected event); waiting requests learn it from resolve_resident

    def _drop_version(self, adapter_id: str, version: int, path: Path, reason: str) -> AdapterRejected:
        """The file of a version that was never validated whole turned out bad: the id
        stops serving (its previous versions were replaced by this file), with a rejection."""
        with self._lock:
            current = self._entries.get(adapter_id)
            if current is not None and current.version == version:
                del self._entries[adapter_id]
        return self.reject(adapter_id, path, reason)

    def _next_version(self, adapter_id: str) -> int:
        version = self._last_version.get(adapter_id, 0) + 1
        self._last_version[adapter_id] = version
        return version

    def quarantine(self, adapter_id: str, version: int, reason: str) -> str:
        """Take a version that fails at compute time out of service; its previous version's
        weights serve again as a new version (or the id has no valid version). -> one line."""
        with self._lock:
            current = self._entries.get(adapter_id)
            if current is None or current.version != version:
                return f"adapter {adapter_id!r} version {version} {reason}; it no longer serves"
            previous = self._previous.pop(adapter_id, None)
            if previous is not None and previous.weights is not None:
                restored = replace(previous, version=self._next_version(adapter_id), loaded_at=time.time())
                self._entries[adapter_id] = restored
                outcome = f"version {previous.version}'s weights serve again as version {restored.version}"
            else:
                del self._entries[adapter_id]
                self._broken[adapter_id] = f"version {version} {reason}"
                restored, outcome = None, "no earlier version to serve"
            self.rejections += 1
        self.on_event({"event": "quarantined", "adapter_id": adapter_id, "version": version, "reason": reason,
                       "serving_version": restored.version if restored else None})
        return f"adapter {adapter_id!r} version {version} {reason}; quarantined, {outcome}"

    def reject(self, adapter_id: str, path: Path, reason: str) -> AdapterRejected:
        reason = one_line(reason)
        with self._lock:
            self.rejections += 1
            serving = self._entries.get(adapter_id)
            if serving is None:
                self._broken[adapter_id] = reason
        self.on_event({"event": "rejected", "adapter_id": adapter_id, "file": path.name, "reason": reason,
                       "serving_version": serving.version if serving else None})
        return AdapterRejected(f"adapter {adapter_id!r} rejected: {reason}")

    def remove(self, adapter_id: str) -> None:
        with self._lock:
            self._broken.pop(adapter_id, None)
            old = self._entries.pop(adapter_id, None) if adapter_id != BASE_ID else None
            self._previous.pop(adapter_id, None)
            self.residency.forget(adapter_id)
        if old is not None:
            self.on_event({"event": "removed", "adapter_id": adapter_id, "version": old.version})

    # ---------------------------------------------------------------- serving
    def _lookup(self, adapter_id: str) -> AdapterEntry:
        with self._lock:
            entry = self._entries.get(adapter_id)
            broken = self._broken.get(adapter_id)
        if entry is None and broken is not None:
            raise AdapterRejected(f"adapter {adapter_id!r} has no valid file: {broken}")
        if entry is None:
            known = ", ".join(self.ids()[:20])
            raise UnknownAdapter(f"unknown adapter {adapter_id!r}; serving: {known}")
        return entry

    def _used(self, adapter_id: str, entry: AdapterEntry) -> AdapterEntry:
        with self._lock:
            current = self._entries.get(adapter_id, entry)
            current.requests += 1
            current.last_used = time.monotonic()
            # requests counted on the entry that will answer, which may already be newer
            return current if current.resident else entry

    def resolve(self, adapter_id: str) -> AdapterEntry:
        """The current version of an adapter, loaded (on this thread if need be);
        raises UnknownAdapter or AdapterRejected."""
        entry = self._lookup(adapter_id)
        if not entry.resident:
            entry = self.load(adapter_id)
        return self._used(adapter_id, entry)

    def resolve_resident(self, adapter_id: str) -> AdapterEntry | None:
        """The current version if resident; else None, and its load is queued on the loader
        thread (`on_loaded(id)` follows). Raises UnknownAdapter, AdapterRejected, and
        LoadQueueFull when the loader has too many adapters queued already."""
        entry = self._lookup(adapter_id)
        if entry.resident:
            return self._used(adapter_id, entry)
        if not self.loads.want(adapter_id):
            raise LoadQueueFull(f"{self.loads.max_queue} adapters are queued for loading; retry later")
        entry = self._lookup(adapter_id)   # loaded already (a loader not started loads on this thread)
        return self._used(adapter_id, entry) if entry.resident else None

    def prefetch(self, adapter_id: str) -> bool:
        """Queue the load of an indexed adapter that is not resident; -> True when it is
        loading now (queued or in flight). False for anything else (resident, unknown,
        broken, the load queue full): the request's validation answers those. Nothing counted."""
        with self._lock:
            entry = self._entries.get(adapter_id)
        if entry is None or entry.resident or not self.loads.want(adapter_id):
            return False
        with self._lock:   # (a loader not started loads on the calling thread, within want)
            entry = self._entries.get(adapter_id)
        return entry is not None and not entry.resident

    def loading_now(self) -> str | None:
        """An adapter the loader is loading at this moment (the longest in flight), if any."""
        return self.loads.current()


    def ids(self) -> list[str]:
        with self._lock:
            return sorted(self._entries)

    def listing(self, offset: int = 0, limit: int | None = None) -> tuple[list[dict], int]:
        """Rows sorted by id, `limit` of them from `offset`; -> (rows, how many in all)."""
        with self._lock:
            rows = {a: e for a, e in self._entries.items()}
            rows.update({a: reason for a, reason in self._broken.items() if a not in rows})
            total = len(rows)
            ids = sorted(rows)[offset:None if limit is None else offset + limit]
            page = [rows[a].describe() if isinstance(rows[a], AdapterEntry) else
                    {"id": a, "version": None, "resident": False, "rejected": rows[a]} for a in ids]
        for row, a in zip(page, ids):
            if row.get("rejected") is None:
                row.update(self.residency.describe(a))
        return page, total
