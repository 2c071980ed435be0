"""Which adapter versions keep their tensors in memory, and in which form: the LRU under
--max-adapters and --max-adapter-mb, the pins, the hand-over to the engine's pool, and the
counters.

A version is resident while its entry has weights. Those weights live once: loaded from
the file (on the loader thread), they are what the version holds until the engine places
it in its stacked pool (server.engine.adapter_forms); from then on they are views of its pool
slot (`adopt`) and the loaded tensors are freed. `weight_bytes` follows what is held: the
loaded tensors' bytes, then the slot's (padding to the pool's widest layout and the fused
q/v factors included), so the byte cap counts what memory the version actually takes.

Two things unload a version, both counted as evictions: this LRU (the least recently used
version past either cap; pinned ids never), whose victims are queued in `unloaded` for the
engine to let their slots go between batches (evictions happen on the loader thread, and
the engine's forms belong to the serving loop); and the engine's pool, when it must reuse
a slot (`unload`). Either way the version reloads from its file on demand.

The store (server.store.store) keeps the table of versions; it hands this object that table, its
lock and its event sink at construction, and every change of what a version holds in
memory is made here. The engine is given this object too (server.engine.engine), so the caps are
set once and its pool never holds more than what is resident.
"""
from __future__ import annotations

import threading
from collections import deque
from dataclasses import replace
from typing import Callable

from server.store.entries import AdapterEntry


class Residency:
    def __init__(self, max_adapters: int, max_bytes: int, pins: tuple[str, ...], entries: dict[str, AdapterEntry],
                 previous: dict[str, AdapterEntry], lock: threading.RLock, on_event: Callable[[dict], None]):
        """entries, previous: the store's current versions and the ones each replaced (id ->
        entry), guarded by `lock`; on_event: where `evicted` events go."""
        self.max_adapters = max_adapters
        self.max_bytes = max_bytes
        self.pins = frozenset(pins)
        self.loads = 0
        self.evictions = 0
        self.counts: dict[str, dict[str, int]] = {}    # id -> {"loads", "evictions"} (ids present only)
        self.unloaded: deque[tuple[str, int]] = deque(maxlen=4096)   # (id, version) evicted, for the engine
        self._entries, self._previous, self._lock, self._on_event = entries, previous, lock, on_event

    def track(self, adapter_id: str) -> dict[str, int]:
        return self.counts.setdefault(adapter_id, {"loads": 0, "evictions": 0})

    def forget(self, adapter_id: str) -> None:
        self.counts.pop(adapter_id, None)

    def loaded(self, adapter_id: str) -> None:
        self.loads += 1
        self.track(adapter_id)["loads"] += 1

    def _resident(self) -> list[AdapterEntry]:
        return [e for e in self._entries.values() if e.weights is not None]

    def resident_count(self) -> int:
        with self._lock:
            return sum(1 for e in self._entries.values() if e.resident)

    def resident_bytes(self) -> int:
        with self._lock:
            return sum(e.weight_bytes for e in self._resident())

    def describe(self, adapter_id: str) -> dict:
        """What a listing row shows of one id's residency: pinned, loads, evictions."""
        return {"pinned": adapter_id in self.pins, **self.counts.get(adapter_id, {})}

    def in_use(self, adapter_id: str) -> bool:
        """Pinned, or its current version resident: a new file for it replaces one in use."""
        with self._lock:
            entry = self._entries.get(adapter_id)
        return adapter_id in self.pins or (entry is not None and entry.weights is not None)

    def keeps(self, adapter_id: str, weight_bytes: int) -> bool:
        """A file just read stays resident: it replaces a resident version, is pinned, or one
        more version of its size fits the caps without unloading any (lock held)."""
        if self.in_use(adapter_id):
            return True
        resident = self._resident()
        return (len(resident) + 1 <= self.max_adapters
                and sum(e.weight_bytes for e in resident) + weight_bytes <= self.max_bytes)

    def evict(self, keep: str) -> None:
        """Unload least recently used versions beyond the count and byte caps."""
        with self._lock:
            while True:
                resident = self._resident()
                used = sum(e.weight_bytes for e in resident)
                if len(resident) <= self.max_adapters and used <= self.max_bytes:
                    return
                victims = [e for e in resident if e.adapter_id != keep and e.adapter_id not in self.pins]
                if not victims:
                    return
                victim = min(victims, key=lambda e: e.last_used)
                self._entries[victim.adapter_id] = replace(victim, weights=None)
                self.unloaded.append((victim.adapter_id, victim.version))
                self._evicted(victim)

    def adopt(self, adapter_id: str, version: int, weights, weight_bytes: int) -> None:
        """The engine placed this version in its pool: `weights` (views of its slot) replace
        the tensors loaded from the file, which are then freed, and the version counts the
        slot's bytes against the budget."""
        with self._lock:
            for table in (self._entries, self._previous):
                entry = table.get(adapter_id)
                if entry is not None and entry.version == version and entry.weights is not None:
                    table[adapter_id] = replace(entry, weights=weights, weight_bytes=weight_bytes)
            self.evict(adapter_id)

    def unload(self, adapter_id: str, version: int) -> None:
        """The engine's pool is about to reuse this version's slot: the version stops being
        resident (it reloads from its file on demand). A pinned version keeps a copy of
        its own instead, outside the pool."""
        with self._lock:
            previous = self._previous.get(adapter_id)
            if previous is not None and previous.version == version:
                self._previous[adapter_id] = replace(previous, weights=None)   # quarantine has no fallback then
            entry = self._entries.get(adapter_id)
            if entry is None or entry.version != version or entry.weights is None:
                return
            if adapter_id in self.pins:
                own = type(entry.weights)({name: t.clone() for name, t in entry.weights.tensors.items()})
                self._entries[adapter_id] = replace(entry, weights=own, weight_bytes=own.nbytes)
                return
            self._entries[adapter_id] = replace(entry, weights=None)
            self._evicted(entry)

    def _evicted(self, entry: AdapterEntry) -> None:
        self.evictions += 1
        self.track(entry.adapter_id)["evictions"] += 1
        self._on_event({"event": "evicted", "adapter_id": entry.adapter_id, "version": entry.version})
