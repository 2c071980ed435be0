"""The adapter store: a watched folder of `.safetensors` files, versioned and hot-swapped.

- A scan every `poll_s` (150 ms; past FULL_SCAN_FILES files, a look at the folder's mtime,
  with a full scan once a second) looks at each `<id>.safetensors` entry (server.folder):
  only regular files (or symlinks to regular files inside the folder) under the size cap
  count; any other entry with such a name is rejected once, and never opened. Other
  suffixes (`.tmp`, `.partial`, ...) and hidden files are ignored, so writers drop
  `NAME.safetensors.tmp` and rename it.
- A renamed-in file (new inode) is loaded on the scan that first sees it. A file changed
  in place (same inode) is loaded only once its (mtime, size) has stayed the same for
  `settle_s`, and its bytes are read once, hashed and parsed from that one read, which
  must match the scan's stat: a half-written or torn file is never published. A failure
  is reported only for a file that has settled (a copy in progress is not "broken").
- A new or replaced file is validated against the served base (the adapter file loader's
  checks: format, fingerprint, the served config and shapes, finite values) and published
  as the next version of its id by swapping one dict entry under a lock. A request
  resolves its entry once, at the start of its batch, so in-flight requests finish on the
  version they started with.
- A bad file is rejected with its reason (event + log line) and the previous version,
  if any, keeps serving. A version that fails at compute time is quarantined: its previous
  version's weights are published again, as a new version. A removed file stops serving;
  versions never go backwards.
- `base` is reserved: the base model with its own fusion and head, no adapter.
- Files present at start-up are indexed, not loaded: their header and metadata are read
  and checked (server.index) and each is listed as version 1, not resident. Tensors load
  on first request, on the loader thread (server.loader) when tail-serve asks through
  `resolve_resident`, or on the calling thread through `resolve`. A file dropped in later
  is validated whole at once (values too) and stays resident only if it replaces a
  resident version, is pinned, or fits the budget without unloading another.
- Resident adapters are capped by count and bytes, the least recently used being unloaded
  (it reloads on demand, as the same version); pinned ids (`pins`) are never unloaded.
"""
from __future__ import annotations

import hashlib
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from server import folder as folder_io
from server.adapter_files import (AdapterRejected, Indexer, LoadedFile, Loader,  # noqa: F401 (importers use store)
                                  safetensors_indexer, safetensors_loader)
from server.loader import LoaderThread

BASE_ID = "base"
SUFFIX = folder_io.SUFFIX


class UnknownAdapter(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class AdapterEntry:
    adapter_id: str
    version: int
    fingerprint: str             # sha256 of the file's bytes (first 16 hex digits); base: its fingerprint
    kinds: list[str]
    size_bytes: int
    path: Path | None = None
    weights: Any = None          # None for `base`, and while unloaded
    weight_bytes: int = 0
    meta: dict = field(default_factory=dict)
    loaded_at: float | None = None
    load_ms: float = 0.0
    requests: int = 0
    last_used: float = 0.0
    file_key: tuple | None = None  # the stat key of the file this version was read from

    @property
    def resident(self) -> bool:
        return self.adapter_id == BASE_ID or self.weights is not None

    def describe(self) -> dict:
        return {"id": self.adapter_id, "version": self.version, "fingerprint": self.fingerprint or None,
                "kinds": self.kinds, "size_bytes": self.size_bytes, "weight_bytes": self.weight_bytes,
                "resident": self.resident, "loaded_at": self.loaded_at, "load_ms": round(self.load_ms, 2),
                "requests": self.requests, "suite": self.meta.get("suite"),
                "base_fingerprint": self.meta.get("base_fingerprint")}


@dataclass
class _FileSeen:
    entry: folder_io.FolderEntry
    since: float                 # time.monotonic() when this stat key was first seen
    new_inode: bool              # not the inode seen before under this name (renamed in)
    tried: bool = False          # loaded once already for this stat key (a quiet attempt)
    handled: bool = False        # published or rejected for this stat key


def file_fingerprint(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def _one_line(text: str, limit: int = 300) -> str:
    return " ".join(str(text).split())[:limit]


class AdapterStore:
    def __init__(self, folder: Path, loader: Loader, base_fingerprint: str,
                 on_event: Callable[[dict], None] = lambda e: None, max_adapters: int = 64,
                 max_bytes: int = 2 << 30, poll_s: float = 0.15, max_file_bytes: int = 256 << 20,
                 settle_s: float | None = None, indexer: Indexer | None = None, pins: tuple[str, ...] = (),
                 max_load_queue: int = 256):
        self.folder = Path(folder)
        self.loader = loader
        self.base_fingerprint = base_fingerprint
        self.on_event = on_event
        self.max_adapters = max_adapters
        self.max_bytes = max_bytes
        self.poll_s = poll_s
        self.max_file_bytes = max_file_bytes
        self.settle_s = 2 * poll_s if settle_s is None else settle_s
        self._lock = threading.RLock()          # guards _entries, _broken, counters
        self._load_lock = threading.Lock()      # one file load at a time (watcher vs lazy loads)
        self._entries: dict[str, AdapterEntry] = {
            BASE_ID: AdapterEntry(BASE_ID, 1, base_fingerprint[:16], [], 0, loaded_at=time.time())}
        self._broken: dict[str, str] = {}       # id -> why its file (with no good version) was rejected
        self._last_version: dict[str, int] = {}
        self._previous: dict[str, AdapterEntry] = {}   # the version each current one replaced
        self._seen: dict[str, _FileSeen] = {}
        self._folder_key: int | None = None     # the folder's mtime at the last full scan
        self._full_at = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.rejections = 0
        self.evictions = 0
        self.loads = 0
        self.indexer = indexer
        self.pins = frozenset(pins)
        self.counts: dict[str, dict[str, int]] = {}   # id -> {"loads", "evictions"} (ids present only)
        self.unloaded: deque[tuple[str, int]] = deque(maxlen=4096)   # (id, version) evicted, for the engine
        self.on_loaded: Callable[[str], None] = lambda adapter_id: None   # a load finished (or failed)
        self.prepare: Callable[[AdapterEntry], None] | None = None       # run on a loaded version before it serves
        self._loader = LoaderThread(self._background_load, lambda a: self.on_loaded(a), max_queue=max_load_queue)

    # ---------------------------------------------------------------- folder scanning
    def initial_scan(self) -> list[str]:
        """Index the files already there (header and metadata checked, no tensor read);
        -> the ids indexed. With no indexer, each is only registered."""
        found = folder_io.scan(self.folder, self.max_file_bytes)
        now, indexed = time.monotonic(), []
        for adapter_id, entry in sorted(found.items()):
            seen = self._seen[adapter_id] = _FileSeen(entry, now, True, handled=True)
            if adapter_id == BASE_ID or entry.problem:
                self._reject(adapter_id, entry.path, entry.problem or
                             "the adapter id 'base' is reserved for the bare base model")
                continue
            try:
                meta, size = self._index(entry.path, entry.key)
            except (folder_io.Changed, FileNotFoundError):
                seen.handled = False        # changing already: the watcher takes it when it settles
                continue
            except AdapterRejected as exc:
                self._reject(adapter_id, entry.path, str(exc))
                continue
            with self._lock:
                self._entries[adapter_id] = AdapterEntry(
                    adapter_id, self._next_version(adapter_id), "", list(meta.get("kinds", [])), size,
                    entry.path, meta=meta, file_key=entry.key)
                self.counts[adapter_id] = {"loads": 0, "evictions": 0}
            indexed.append(adapter_id)
        return indexed

    def _index(self, path: Path, key: tuple) -> tuple[dict, int]:
        """(metadata, file size) from the header alone; raises AdapterRejected, Changed."""
        if self.indexer is None:
            return {}, key[1]
        try:
            return self.indexer(path, self.max_file_bytes, key)
        except folder_io.Unreadable as exc:
            raise AdapterRejected(str(exc)) from None

    # A large folder is stat'ed file by file only every FULL_SCAN_S (1,000 files: ~15 ms of
    # Python holding the GIL from the serving loop); in between, a scan looks at the folder's
    # own mtime, which any file dropped in, renamed or removed changes. A file written in
    # place (same name, no rename) is then seen within FULL_SCAN_S instead of poll_s.
    FULL_SCAN_FILES = 64
    FULL_SCAN_S = 1.0

    def _quiet(self) -> bool:
        """Nothing can have changed since the last full scan that a full scan would see now."""
        if len(self._seen) <= self.FULL_SCAN_FILES or time.monotonic() - self._full_at >= self.FULL_SCAN_S:
            return False
        try:
            folder_key = os.stat(self.folder).st_mtime_ns
        except OSError:
            return False
        return folder_key == self._folder_key and all(seen.handled for seen in self._seen.values())

    def poll_once(self) -> None:
        """One scan (stat only), then the loads it found due, each on its own: an entry
        that cannot be read is rejected once and never holds up the others."""
        if self._quiet():
            return
        try:
            self._folder_key = os.stat(self.folder).st_mtime_ns   # before listing: a change during it shows
        except OSError:
            self._folder_key = None
        self._full_at = time.monotonic()
        found = folder_io.scan(self.folder, self.max_file_bytes)
        now, due = time.monotonic(), []
        for adapter_id, entry in found.items():
            seen = self._seen.get(adapter_id)
            if seen is None or seen.entry.key != entry.key:
                renamed_in = seen is None or seen.entry.inode != entry.inode
                seen = self._seen[adapter_id] = _FileSeen(entry, now, renamed_in)
            if seen.handled:
                continue
            settled = now - seen.since >= self.settle_s and seen.since < now
            if adapter_id == BASE_ID or entry.problem:
                seen.handled = True
                self._reject(adapter_id, entry.path, entry.problem or
                             "the adapter id 'base' is reserved for the bare base model")
            elif settled or (seen.new_inode and not seen.tried):
                due.append((adapter_id, seen, settled))
        due.sort(key=lambda d: d[1].entry.key[1])   # smallest first: a big file delays no small one
        for adapter_id, seen, settled in due:
            # A renamed-in file is complete: it loads at once. A failure before the file
            # has settled may be a copy in progress, so it is only reported once settled.
            seen.tried = True
            try:
                self._load_and_publish(adapter_id, seen.entry.path, quiet=not settled, expect_key=seen.entry.key)
                seen.handled = True
            except folder_io.Changed:
                pass  # written to while read: a later scan sees the new stat
            except AdapterRejected:
                seen.handled = settled
        for adapter_id in [a for a in self._seen if a not in found]:
            del self._seen[adapter_id]
            self._remove(adapter_id)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._watch, name="adapter-watcher", daemon=True)
        self._thread.start()
        self._loader.start()

    def stop(self) -> None:
        self._stop.set()
        self._loader.stop()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _watch(self) -> None:
        last_error = ""
        while not self._stop.wait(self.poll_s):
            try:
                self.poll_once()
                last_error = ""
            except Exception as exc:  # the watcher must outlive any one bad file system moment
                reason = _one_line(f"{type(exc).__name__}: {exc}")
                if reason != last_error:   # reported when it starts, not every scan
                    self.on_event({"event": "watcher_error", "reason": reason})
                last_error = reason

    # ---------------------------------------------------------------- loading and publishing
    def _load_and_publish(self, adapter_id: str, path: Path, quiet: bool = False,
                          expect_key: tuple | None = None) -> AdapterEntry:
        """A new or changed file: read once, validate whole, publish; quiet: a failure raises
        without a rejection event. It stays resident if it replaces a resident version, is
        pinned, or fits the budget as it is (a new file does not unload one in use)."""
        with self._load_lock:
            start = time.perf_counter()
            try:
                now = folder_io.inspect(path, self.folder, self.max_file_bytes)   # what it is by now
                if now.problem:
                    raise folder_io.Unreadable(now.problem)
                data, key = folder_io.read_regular(path, self.max_file_bytes, expect_key)
                loaded = self.loader(path, data)
            except (FileNotFoundError, folder_io.Unreadable, AdapterRejected) as exc:
                reason = "file disappeared while loading" if isinstance(exc, FileNotFoundError) else str(exc)
                if quiet:
                    raise AdapterRejected(reason) from None
                with self._lock:
                    serving = self._entries.get(adapter_id)
                    if serving is not None and serving.weights is None:
                        # not in memory, and its file is gone: that version has nothing left to serve
                        del self._entries[adapter_id]
                raise self._reject(adapter_id, path, reason) from None
            fingerprint = file_fingerprint(data)
            with self._lock:
                serving = self._entries.get(adapter_id)
            if adapter_id in self.pins or (serving is not None and serving.weights is not None):
                # a hot swap of a version in use: its first batches' work done here, not in them
                self._prepare(AdapterEntry(adapter_id, self._last_version.get(adapter_id, 0) + 1, fingerprint, [],
                                           len(data), path, loaded.weights, meta=loaded.meta))
            load_ms = (time.perf_counter() - start) * 1000
            with self._lock:
                old = self._entries.get(adapter_id)
                self._broken.pop(adapter_id, None)
                keep = (adapter_id in self.pins or (old is not None and old.weights is not None)
                        or self._fits(loaded.weight_bytes))
                weights = loaded.weights if keep else None
                if old is not None and old.fingerprint == fingerprint:
                    entry = replace(old, weights=weights if weights is not None else old.weights, path=path, loaded_at=time.time(),
                                    load_ms=load_ms, file_key=key)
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
                self.counts.setdefault(adapter_id, {"loads": 0, "evictions": 0})
                self._evict(keep=adapter_id)
        if event:
            self.on_event({"event": event, "adapter_id": adapter_id, "version": entry.version,
                           "fingerprint": fingerprint, "kinds": entry.kinds, "load_ms": round(load_ms, 1),
                           "previous_version": old.version if old else None, "resident": entry.resident})
        return entry

    def _fits(self, weight_bytes: int) -> bool:
        """One more resident adapter of this size fits the caps without unloading any (lock held)."""
        resident = [e for e in self._entries.values() if e.weights is not None]
        return (len(resident) + 1 <= self.max_adapters
                and sum(e.weight_bytes for e in resident) + weight_bytes <= self.max_bytes)

    def load(self, adapter_id: str) -> AdapterEntry:
        """Make the current version of an indexed or unloaded adapter resident (the same
        version: its file must be the one it was indexed from). Raises UnknownAdapter,
        AdapterRejected (a bad file is rejected and its id stops serving)."""
        with self._load_lock:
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
                now = folder_io.inspect(entry.path, self.folder, self.max_file_bytes)   # what the name is by now
                if now.problem:
                    raise folder_io.Unreadable(now.problem)
                data, _ = folder_io.read_regular(entry.path, self.max_file_bytes, entry.file_key)
                loaded = self.loader(entry.path, data)
            except (folder_io.Changed, FileNotFoundError):
                raise AdapterRejected(f"adapter {adapter_id!r}: its file changed while being read; "
                                      f"it is served once the new file settles") from None
            except (folder_io.Unreadable, AdapterRejected) as exc:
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
                self.loads += 1
                self.counts.setdefault(adapter_id, {"loads": 0, "evictions": 0})["loads"] += 1
                self._evict(keep=adapter_id)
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
                               "reason": _one_line(f"{type(exc).__name__}: {exc}")})

    def _background_load(self, adapter_id: str) -> None:
        try:
            self.load(adapter_id)
        except (AdapterRejected, UnknownAdapter):
            pass   # reported (rejected event); waiting requests learn it from resolve_resident

    def _drop_version(self, adapter_id: str, version: int, path: Path, reason: str) -> AdapterRejected:
        """The file of a version that was never validated whole turned out bad: the id
        stops serving (its previous versions were replaced by this file), with a rejection."""
        with self._lock:
            current = self._entries.get(adapter_id)
            if current is not None and current.version == version:
                del self._entries[adapter_id]
        return self._reject(adapter_id, path, reason)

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

    def _reject(self, adapter_id: str, path: Path, reason: str) -> AdapterRejected:
        reason = _one_line(reason)
        with self._lock:
            self.rejections += 1
            serving = self._entries.get(adapter_id)
            if serving is None:
                self._broken[adapter_id] = reason
        self.on_event({"event": "rejected", "adapter_id": adapter_id, "file": path.name, "reason": reason,
                       "serving_version": serving.version if serving else None})
        return AdapterRejected(f"adapter {adapter_id!r} rejected: {reason}")

    def _remove(self, adapter_id: str) -> None:
        with self._lock:
            self._broken.pop(adapter_id, None)
            old = self._entries.pop(adapter_id, None) if adapter_id != BASE_ID else None
            self._previous.pop(adapter_id, None)
            self.counts.pop(adapter_id, None)
        if old is not None:
            self.on_event({"event": "removed", "adapter_id": adapter_id, "version": old.version})

    def _evict(self, keep: str) -> None:
        """Unload least recently used adapters beyond the count and byte caps (lock held)."""
        while True:
            resident = [e for e in self._entries.values() if e.weights is not None]
            used = sum(e.weight_bytes for e in resident)
            if len(resident) <= self.max_adapters and used <= self.max_bytes:
                return
            victims = [e for e in resident if e.adapter_id != keep and e.adapter_id not in self.pins]
            if not victims:
                return
            victim = min(victims, key=lambda e: e.last_used)
            self._entries[victim.adapter_id] = replace(victim, weights=None)
            self.evictions += 1
            self.counts.setdefault(victim.adapter_id, {"loads": 0, "evictions": 0})["evictions"] += 1
            self.unloaded.append((victim.adapter_id, victim.version))
            self.on_event({"event": "evicted", "adapter_id": victim.adapter_id, "version": victim.version})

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
        if not self._loader.want(adapter_id):
            raise LoadQueueFull(f"{self._loader.max_queue} adapters are queued for loading; retry later")
        entry = self._lookup(adapter_id)   # loaded already (a loader not started loads on this thread)
        return self._used(adapter_id, entry) if entry.resident else None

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
                row["pinned"] = a in self.pins
                row.update(self.counts.get(a, {}))
        return page, total

    def resident_count(self) -> int:
        with self._lock:
            return sum(1 for e in self._entries.values() if e.resident)

    def resident_bytes(self) -> int:
        with self._lock:
            return sum(e.weight_bytes for e in self._entries.values() if e.weights is not None)


class LoadQueueFull(RuntimeError):
    """The loader thread has too many adapters queued; str(err) is one line."""
