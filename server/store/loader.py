"""The adapter loader: adapters' tensors are read and validated here, off the serving loop.

One queue, two lanes. A request whose adapter is not resident asks for its load with
`want(id)`; the folder watcher hands over the load of a file dropped in or replaced with
`run_scan(id, fn)` and waits for it. Request loads go first, oldest first; a scan's load
starts only when no request load is waiting, so a cold request never waits behind a folder
scan, only behind the request loads asked before it and the loads already in flight.
WORKERS threads take loads from the queue, one id never on two of them at once. The store
reads a file's bytes outside its one-load-at-a-time section (server.store.store), so a slow read
(a slow disk, a network folder) holds up its own load and not the ones queued behind it.

An id already queued or loading for a request is not queued twice; past `max_queue` ids,
`want` refuses (the caller answers `overloaded`), so the queue cannot grow without bound.
After each request load `on_done(id)` is called (loaded or not: the waiting requests look
again).

Every load is recorded: its lane, when it was asked for, started and ended
(time.monotonic(), in ms) and whether it ended loaded; the last RECORDS are kept
(`records`, `summary`: the queue wait and the load time, p50/p99/max).
"""
from __future__ import annotations

import logging
import statistics
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any, Callable

from toolbox.percentile import percentile

log = logging.getLogger("tail-serve")

REQUEST, SCAN = "request", "scan"


@dataclass
class _Job:
    adapter_id: str
    lane: str                                  # REQUEST or SCAN
    asked: float                               # time.monotonic() when it was queued
    fn: Callable[[], Any] | None = None        # a scan's load
    started: float = 0.0
    done: threading.Event = field(default_factory=threading.Event)
    result: Any = None
    error: BaseException | None = None


class LoadStopped(RuntimeError):
    """The loader stopped before a queued scan load could run."""


class LoaderThread:
    WORKERS = 2
    RECORDS = 4096
    TYPICAL_S = 0.02          # a load's time before any was measured (small preset: 8-13 ms)

    def __init__(self, load: Callable[[str], bool], on_done: Callable[[str], None], max_queue: int = 256,
                 workers: int = WORKERS):
        """load(id) -> whether the adapter ended loaded (a request's load); on_done(id) after it."""
        self.load = load
        self.on_done = on_done
        self.max_queue = max_queue
        self.workers = max(1, workers)
        self._requests: OrderedDict[str, _Job] = OrderedDict()
        self._scans: deque[_Job] = deque()
        self._running: dict[str, _Job] = {}        # id -> its load in flight
        self._cond = threading.Condition()
        self._stopping = False
        self._threads: list[threading.Thread] = []
        self._records: deque[tuple] = deque(maxlen=self.RECORDS)
        self._recent: deque[float] = deque(maxlen=32)   # request loads' times (s), for estimates
        self.moved_at = 0.0       # time.monotonic() when a load last started or ended

    # ---------------------------------------------------------------- asking
    def want(self, adapter_id: str) -> bool:
        """Queue a request's load; False when the queue is full (nothing queued)."""
        with self._cond:
            running = self._running.get(adapter_id)
            if adapter_id in self._requests or (running is not None and running.lane == REQUEST):
                return True
            if len(self._requests) >= self.max_queue:
                return False
            self._requests[adapter_id] = _Job(adapter_id, REQUEST, time.monotonic())
            self._cond.notify()
            inline = not self._threads
        if inline:   # not started (in-process use): load on the caller's thread
            self._work_one()
        return True

    def run_scan(self, adapter_id: str, fn: Callable[[], Any]) -> Any:
        """Run fn() (the watcher's load of `adapter_id`'s file) on a worker once no request load
        waits; -> its result, its exception raised here. Not started: on this thread."""
        job = _Job(adapter_id, SCAN, time.monotonic(), fn)
        with self._cond:
            if self._stopping:
                raise LoadStopped("the adapter loader has stopped")
            inline = not self._threads
            if not inline:
                self._scans.append(job)
                self._cond.notify()
        if inline:
            with self._cond:
                self._start(job)
            self._execute(job)
        job.done.wait()
        if job.error is not None:
            raise job.error
        return job.result

    # ---------------------------------------------------------------- what is going on
    def current(self) -> str | None:
        """An id being loaded now (the longest in flight), if any."""
        with self._cond:
            return min(self._running.values(), key=lambda j: j.started).adapter_id if self._running else None

    def in_flight(self) -> list[str]:
        with self._cond:
            return list(self._running)

    def queued(self) -> int:
        with self._cond:
            return len(self._requests) + len(self._scans) + len(self._running)

    def progress(self, adapter_id: str, within_s: float) -> str | None:
        """"loading" (in flight), "queued" (waiting while the queue moves: a worker is free, or
        some load started or ended within `within_s`), "stalled" (waiting behind loads in flight
        on every worker, none of which started or ended for that long), or None (neither
        queued nor loading)."""
        with self._cond:
            if adapter_id in self._running:
                return "loading"
            if adapter_id in self._requests:
                busy = len(self._running) >= self.workers
                return "stalled" if busy and time.monotonic() - self.moved_at > within_s else "queued"
            return None

    def eta_s(self, adapter_id: str) -> float:
        """When `adapter_id`'s load should have ended, from now: the request loads ahead of it
        (and its own) at the recent load time, shared by the workers; the time of one load if
        it is neither queued nor in flight."""
        with self._cond:
            typical = statistics.median(self._recent) if self._recent else self.TYPICAL_S
            job = self._running.get(adapter_id)
            if job is not None:
                return max(typical - (time.monotonic() - job.started), typical / 2)
            ahead = list(self._requests).index(adapter_id) if adapter_id in self._requests else 0
            return typical * (ahead // self.workers + 1) + typical * (len(self._running) >= self.workers)

    def records(self, last: int | None = None) -> list[dict]:
        """The kept loads, oldest first (the last `last` of them): {"id", "lane", "asked_ms",
        "started_ms" (a loader thread took it: its file read begins; from there to "ended_ms" is
        the read, any wait for the one-load section, the parse and the preparation), "ended_ms",
        "loaded"}, times from time.monotonic()."""
        with self._cond:
            rows = list(self._records)
        rows = rows if last is None else rows[max(0, len(rows) - last):]
        return [{"id": a, "lane": lane, "asked_ms": round(asked * 1000, 2), "started_ms": round(started * 1000, 2),
                 "ended_ms": round(ended * 1000, 2), "loaded": ok} for a, lane, asked, started, ended, ok in rows]

    def summary(self, lane: str = REQUEST) -> dict:
        """Over the kept loads of one lane: how many, queue wait (asked to started) and load
        time (started to ended), p50/p99/max in ms."""
        return summarize(self.records(), lane)

    # ---------------------------------------------------------------- running
    def start(self) -> None:
        with self._cond:
            self._threads = [threading.Thread(target=self._run, name=f"adapter-loader-{i}", daemon=True)
                             for i in range(self.workers)]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            left, self._scans = list(self._scans), deque()
            self._cond.notify_all()
        for job in left:       # the watcher waiting on one of these goes on
            job.error = LoadStopped("the adapter loader stopped before this load ran")
            job.done.set()
        for t in self._threads:
            t.join(timeout=5)

    def _next(self) -> _Job | None:
        """The oldest request load whose id is not in flight, else the oldest such scan (lock held)."""
        for adapter_id, job in self._requests.items():
            if adapter_id not in self._running:
                del self._requests[adapter_id]
                return job
        for job in self._scans:
            if job.adapter_id not in self._running:
                self._scans.remove(job)
                return job
        return None

    def _start(self, job: _Job) -> None:
        job.started = self.moved_at = time.monotonic()
        self._running[job.adapter_id] = job

    def _run(self) -> None:
        while True:
            with self._cond:
                job = None
                while not self._stopping and (job := self._next()) is None:
                    self._cond.wait()
                if job is None:
                    return
                self._start(job)
            self._execute(job)

    def _work_one(self) -> None:
        with self._cond:
            job = self._next()
            if job is None:
                return
            self._start(job)
        self._execute(job)

    def _execute(self, job: _Job) -> None:
        loaded = False
        try:
            if job.lane == SCAN:
                job.result = job.fn()
                loaded = True
            else:
                loaded = bool(self.load(job.adapter_id))
        except Exception as exc:  # the loader must outlive any one file
            if job.lane == SCAN:
                job.error = exc
            else:
                log.exception("loading adapter %s failed", job.adapter_id)
        finally:
            ended = time.monotonic()
            with self._cond:
                self._running.pop(job.adapter_id, None)
                self.moved_at = ended
                self._records.append((job.adapter_id, job.lane, job.asked, job.started, ended, loaded))
                if job.lane == REQUEST and loaded:
                    self._recent.append(ended - job.started)
                self._cond.notify_all()    # a load of the same id may start now
            job.done.set()
            if job.lane == REQUEST:
                try:
                    self.on_done(job.adapter_id)
                except Exception:
                    log.exception("after loading adapter %s", job.adapter_id)


def summarize(records: list[dict], lane: str | None = REQUEST) -> dict:
    """Load records (LoaderThread.records) of one lane (None: all): {"loads", "queue_wait_p50_ms",
    "queue_wait_p99_ms", "queue_wait_max_ms", "load_p50_ms", "load_p99_ms", "load_max_ms"}."""
    rows = [r for r in records if lane is None or r["lane"] == lane]
    waits = [r["started_ms"] - r["asked_ms"] for r in rows]
    times = [r["ended_ms"] - r["started_ms"] for r in rows]
    out: dict = {"loads": len(rows)}
    for name, values in (("queue_wait", waits), ("load", times)):
        out[f"{name}_p50_ms"] = percentile(values, 50, 1)
        out[f"{name}_p99_ms"] = percentile(values, 99, 1)
        out[f"{name}_max_ms"] = round(max(values), 1) if values else None
    return out
