"""Handing memory the process has freed back to the system (glibc's malloc_trim).

glibc keeps freed memory in its heaps for reuse, and after a large block is freed it
raises its mmap threshold so that later blocks of that size come from the heaps too. A
server that loads and evicts adapters (file bytes, loaded tensors freed once pooled) and
drops sessions' frames churns exactly such blocks: in-process, 200 adapters touched under
a 32-adapter budget left RSS 171 MB over the base with 76 MB of live tensors; one
malloc_trim(0) brought it to 102 MB. So the serving loop trims between batches, at most
once every `interval_s` and only after some churn (loads, evictions, dropped sessions).
"""
from __future__ import annotations

import ctypes
import time


class HeapTrimmer:
    def __init__(self, interval_s: float = 2.0):
        self.interval_s = interval_s
        try:
            self._trim = ctypes.CDLL(None).malloc_trim   # glibc only; elsewhere this does nothing
        except (OSError, AttributeError):
            self._trim = None
        self._churn = 0
        self._at = 0.0
        self.trims = 0
        self.last_ms = 0.0

    def maybe(self, churn: int) -> bool:
        """Trim if `churn` (a count that grows with frees) moved and interval_s has passed."""
        now = time.monotonic()
        if self._trim is None or churn == self._churn or now - self._at < self.interval_s:
            return False
        start = time.perf_counter()
        self._trim(0)
        self.last_ms = (time.perf_counter() - start) * 1000
        self._churn, self._at, self.trims = churn, now, self.trims + 1
        return True
