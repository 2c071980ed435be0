"""A rebuild of the engine's adapter pool on a thread of its own, so that no batch waits for it.

An adapter whose tensors the pool's layout lacks (a kind it has not held, a larger rank)
needs a new pool: every member stacked again, tens of milliseconds for a few dozen
small-preset members, during which a rebuild in line would hold up every client's batch.
Instead the engine starts one of these, and until it lands the rows of such adapters run
apart, as single-adapter passes on their own weights (server.engine.engine.Engine.run).

The thread only reads: each member's weights (views of the old pool's slots, or the loaded
tensors of a newcomer) and the base's fusion and head parameters. The serving loop goes on
changing the old pool meanwhile (a slot released and written over, a member let go); what
the build copied of such a member is not trusted when it lands (Engine._land_build keeps
only the members whose weights are still the very objects it was given).
"""
from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import torch

log = logging.getLogger("tail-serve")


def build_worker() -> ThreadPoolExecutor:
    """The one thread an engine's builds run on, kept between builds, so that the pools it
    allocates come from one malloc arena (glibc may give each new thread one of its own)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="tail-pool-build")


class PoolBuild:
    def __init__(self, model, members: dict, free_slots: int, layout, newcomers: set, worker: ThreadPoolExecutor):
        """members: (id, version) -> weights to stack, most recently used last; newcomers:
        those of them not in the pool being replaced; worker: build_worker()."""
        self.members = dict(members)
        self.newcomers = set(newcomers)
        self.released: set = set()        # versions let go while it ran (not to be kept)
        self.pool = None
        self.error: str | None = None
        self.seconds: float | None = None
        self.done = threading.Event()
        self._started = time.perf_counter()
        worker.submit(self._build, model, free_slots, layout)

    def _build(self, model, free_slots: int, layout) -> None:
        from adapters.pool import AdapterPool

        try:
            with torch.inference_mode():   # the serving loop's pools are inference tensors too
                self.pool = AdapterPool(model, self.members, free_slots=free_slots, layout=layout)
        except Exception as exc:  # e.g. out of memory: the engine goes on with the old pool
            self.error = f"{type(exc).__name__}: {exc}"
            log.warning("adapter pool build failed: %s", self.error)
        finally:
            self.seconds = time.perf_counter() - self._started
            self.done.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.done.wait(timeout_s)
