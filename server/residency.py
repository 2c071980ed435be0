"""Which adapter versions keep their tensors in memory: the LRU under --max-adapters and
--max-adapter-mb, and its counters.

A version is resident while its entry has weights. Those weights live once: loaded from
the file (on the loader thread), they are what the version holds until the engine places
it in its stacked pool (server.engine); from then on they are views of its pool slot
(`AdapterStore.adopt`) and the loaded tensors are freed. `weight_bytes` follows what is
held: the loaded tensors' bytes, then the slot's (padding to the pool's widest layout
and the fused q/v factors included), so the byte cap counts what memory the version
actually takes.

Two things unload a version, both counted as evictions: this LRU (the least recently used
version past either cap; pinned ids never), whose victims are queued in `unloaded` for the
engine to let their slots go between batches; and the engine's pool, when it must reuse
a slot (`AdapterStore.unload`). Either way the version reloads from its file on demand.
"""
from __future__ import annotations

from collections import deque
from dataclasses import replace
from typing import Callable

from server.entries import AdapterEntry


class Residency:
    def __init__(self, max_adapters: int, max_bytes: int, pins: tuple[str, ...] = ()):
        self.max_adapters = max_adapters
        self.max_bytes = max_bytes
        self.pins = frozenset(pins)
        self.loads = 0
        self.evictions = 0
        self.counts: dict[str, dict[str, int]] = {}    # id -> {"loads", "evictions"} (ids present only)
        self.unloaded: deque[tuple[str, int]] = deque(maxlen=4096)   # (id, version) evicted, for the engine

    def track(self, adapter_id: str) -> dict[str, int]:
        return self.counts.setdefault(adapter_id, {"loads": 0, "evictions": 0})

    def forget(self, adapter_id: str) -> None:
        self.counts.pop(adapter_id, None)

    def loaded(self, adapter_id: str) -> None:
        self.loads += 1
        self.track(adapter_id)["loads"] += 1

    @staticmethod
    def resident(entries: dict[str, AdapterEntry]) -> list[AdapterEntry]:
        return [e for e in entries.values() if e.weights is not None]

    def fits(self, entries: dict[str, AdapterEntry], weight_bytes: int) -> bool:
        """One more resident version of this size fits the caps without unloading any."""
        resident = self.resident(entries)
        return (len(resident) + 1 <= self.max_adapters
                and sum(e.weight_bytes for e in resident) + weight_bytes <= self.max_bytes)

    def evict(self, entries: dict[str, AdapterEntry], keep: str, on_event: Callable[[dict], None]) -> None:
        """Unload least recently used versions beyond the count and byte caps (the store's lock held)."""
        while True:
            resident = self.resident(entries)
            used = sum(e.weight_bytes for e in resident)
            if len(resident) <= self.max_adapters and used <= self.max_bytes:
                return
            victims = [e for e in resident if e.adapter_id != keep and e.adapter_id not in self.pins]
            if not victims:
                return
            victim = min(victims, key=lambda e: e.last_used)
            entries[victim.adapter_id] = replace(victim, weights=None)
            self.unloaded.append((victim.adapter_id, victim.version))
            self._evicted(victim, on_event)

    def unload(self, entries: dict[str, AdapterEntry], adapter_id: str, version: int,
               on_event: Callable[[dict], None]) -> bool:
        """The engine's pool let this version's slot go: it is no longer resident (lock held)."""
        entry = entries.get(adapter_id)
        if entry is None or entry.version != version or entry.weights is None:
            return False
        entries[adapter_id] = replace(entry, weights=None)
        self._evicted(entry, on_event)
        return True

    def _evicted(self, entry: AdapterEntry, on_event: Callable[[dict], None]) -> None:
        self.evictions += 1
        self.track(entry.adapter_id)["evictions"] += 1
        on_event({"event": "evicted", "adapter_id": entry.adapter_id, "version": entry.version})
