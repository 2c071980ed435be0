"""The loader thread: adapters' tensors are read and validated here, off the serving loop.

The serving loop asks for an adapter that is not resident with `want(id)` and goes on with
other requests; the loader loads queued ids one at a time, oldest first, and calls
`on_done(id)` after each (loaded or not: the waiting requests look again). An id already
queued or loading is not queued twice; past `max_queue` ids, `want` refuses (the caller
answers `overloaded`), so the queue cannot grow without bound.
"""
from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from typing import Callable

log = logging.getLogger("tail-serve")


class LoaderThread:
    def __init__(self, load: Callable[[str], None], on_done: Callable[[str], None], max_queue: int = 256):
        self.load = load
        self.on_done = on_done
        self.max_queue = max_queue
        self._queue: OrderedDict[str, None] = OrderedDict()
        self._current: str | None = None
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None

    def want(self, adapter_id: str) -> bool:
        """Queue a load; False when the queue is full (nothing queued)."""
        with self._cond:
            if adapter_id in self._queue or adapter_id == self._current:
                return True
            if len(self._queue) >= self.max_queue:
                return False
            self._queue[adapter_id] = None
            self._cond.notify()
        if self._thread is None:   # not started (in-process use): load on the caller's thread
            self._run_one()
        return True

    def current(self) -> str | None:
        """The id being loaded now, if any."""
        return self._current

    def queued(self) -> int:
        with self._cond:
            return len(self._queue) + (self._current is not None)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="adapter-loader", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
            self._run_one()

    def _run_one(self) -> None:
        with self._cond:
            if not self._queue:
                return
            adapter_id, _ = self._queue.popitem(last=False)
            self._current = adapter_id
        try:
            self.load(adapter_id)
        except Exception:  # the loader must outlive any one file
            log.exception("loading adapter %s failed", adapter_id)
        finally:
            with self._cond:
                self._current = None
            try:
                self.on_done(adapter_id)
            except Exception:
                log.exception("after loading adapter %s", adapter_id)
