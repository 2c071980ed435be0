"""Requests waiting for their adapter's tensors to load, bounded in number and in time.

A request whose adapter is not resident is parked here while the loader thread loads it;
the batches of other adapters go on meanwhile. When a load ends (`wake(id)`, from the
loader thread) the requests for that adapter go back to the serving loop, which looks
the adapter up again: it serves them, or answers why not (a bad file, say). At most
`max_waiting` requests wait at once (the next is answered `overloaded`). Past `timeout_s`
from its arrival a request comes out (`expired`) for the serving loop to look at its load:
one whose load is in flight, or queued while the loads ahead move, is parked again, and
none waits past `limit_s` (2 x timeout_s unless given); the rest are answered
`adapter_loading` with when to retry (server.scheduling.batcher).
"""
from __future__ import annotations

import threading
from collections import OrderedDict


class WaitRoom:
    def __init__(self, max_waiting: int = 256, timeout_s: float = 2.0, limit_s: float | None = None):
        self.max_waiting = max_waiting
        self.timeout_s = timeout_s
        self.limit_s = max(timeout_s, 2 * timeout_s if limit_s is None else limit_s)
        self._parked: OrderedDict[str, list] = OrderedDict()   # adapter id -> [(deadline, pending)]
        self._count = 0
        self._lock = threading.Lock()
        self._woken: set[str] = set()
        self.woken = threading.Event()   # some load ended since the serving loop last looked

    def __len__(self) -> int:
        return self._count

    def park(self, adapter_id: str, pending, deadline: float) -> bool:
        """Wait for `adapter_id`'s load until `deadline` (perf_counter); False when full."""
        if self._count >= self.max_waiting:
            return False
        self._parked.setdefault(adapter_id, []).append((deadline, pending))
        self._count += 1
        return True

    def oldest(self, adapter_id: str) -> float | None:
        """When the oldest request waiting for `adapter_id` was taken in (perf_counter), or None."""
        rows = self._parked.get(adapter_id)
        return min(p.received for _, p in rows) if rows else None

    def wake(self, adapter_id: str) -> None:
        """A load of `adapter_id` ended (any thread)."""
        with self._lock:
            self._woken.add(adapter_id)
        self.woken.set()

    def released(self) -> list:
        """The requests whose adapter's load ended since the last call, oldest first."""
        self.woken.clear()
        with self._lock:
            woken, self._woken = self._woken, set()
        out = []
        for adapter_id in woken:
            out += [pending for _, pending in self._parked.pop(adapter_id, [])]
        self._count -= len(out)
        return sorted(out, key=lambda p: p.received)

    def expired(self, now: float) -> list:
        """The requests past their deadline, taken out."""
        out = []
        for adapter_id in list(self._parked):
            rows = self._parked[adapter_id]
            keep = [(d, p) for d, p in rows if d > now]
            out += [p for d, p in rows if d <= now]
            if keep:
                self._parked[adapter_id] = keep
            else:
                del self._parked[adapter_id]
        self._count -= len(out)
        return out

    def overdue(self, now: float, loads) -> tuple[list, list]:
        """The requests past their deadline, taken out and looked at. One whose load is in flight,
        or queued while some load started or ended within timeout_s, is parked again (looked at
        every timeout_s / 4, never past limit_s from its arrival). -> (those whose load is neither
        queued nor in flight any more: to look their adapter up again, [(pending, retry_after_ms,
        why), ...]: to answer adapter_loading). loads: server.store.loader.LoaderThread, or None."""
        again, answer = [], []
        for pending in self.expired(now):
            adapter_id = pending.request.adapter_id
            state = loads.progress(adapter_id, self.timeout_s) if loads is not None else None
            limit = pending.received + self.limit_s
            if now < limit and state in ("loading", "queued"):
                pending.deadline = min(limit, now + self.timeout_s / 4)
                if self.park(adapter_id, pending, pending.deadline):
                    continue
            elif now < limit and state is None:
                again.append(pending)
                continue
            if state == "stalled":
                retry_ms = round(self.timeout_s * 1000)
                why = f"is queued behind loads that have not moved for {retry_ms} ms (--load-timeout-ms)"
            else:
                retry_ms = max(50, round(1000 * (loads.eta_s(adapter_id) if loads is not None else self.timeout_s)))
                why = f"did not load within {self.limit_s * 1000:.0f} ms (twice --load-timeout-ms)"
            answer.append((pending, retry_ms, why))
        return again, answer

    def take_all(self) -> list:
        out = [p for rows in self._parked.values() for _, p in rows]
        self._parked.clear()
        self._count = 0
        return out
