"""Per-adapter serving metrics: what `<ns>/metrics` answers (JSON) and `--metrics-port` serves
in the Prometheus text format.

Per adapter id: requests served, error replies, latency p50/p99 (receive to reply, over
its last WINDOW replies) and a latency histogram over every reply (BUCKETS_MS; Prometheus
`tail_adapter_latency_ms_bucket`, which replicas' series can be summed), loads (tensors
read from its file: on first request, when dropped in, at each hot swap) and evictions
(unloaded by the LRU budget), resident or not. Rows exist only for ids the store knows, and go when
their file goes, so the table is bounded by the folder, not by what clients send.

ServingStats: the whole server's counts and recent latencies (health and the summary log).
"""
from __future__ import annotations

import bisect
import threading
import time
from collections import deque

import numpy as np

from toolbox.percentile import p50_p99

WINDOW = 512
BUCKETS_MS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000)   # upper bounds; +Inf past the last


class _Row:
    __slots__ = ("requests", "errors", "ring", "filled", "at", "buckets", "total_ms")

    def __init__(self):
        self.requests = 0
        self.errors = 0
        self.ring = np.zeros(WINDOW, dtype=np.float32)
        self.filled = 0
        self.at = 0
        self.buckets = [0] * (len(BUCKETS_MS) + 1)   # per bucket, not cumulative; the last is +Inf
        self.total_ms = 0.0

    def add(self, latency_ms: float) -> None:
        self.ring[self.at] = latency_ms
        self.at = (self.at + 1) % WINDOW
        self.filled = min(WINDOW, self.filled + 1)
        self.buckets[bisect.bisect_left(BUCKETS_MS, latency_ms)] += 1   # le: a bound counts what equals it
        self.total_ms += latency_ms

    def histogram(self) -> tuple[list[tuple[str, int]], float]:
        """-> ([(le, cumulative count), ..., ("+Inf", all)], sum of latencies in ms)."""
        out, running = [], 0
        for bound, n in zip([*map(str, map(float, BUCKETS_MS)), "+Inf"], list(self.buckets)):
            running += n
            out.append((bound, running))
        return out, self.total_ms

    def percentiles(self) -> tuple[float | None, float | None]:
        return p50_p99(self.ring[: self.filled], 2)


class AdapterMetrics:
    def __init__(self, store):
        self.store = store
        self._rows: dict[str, _Row] = {}
        self._lock = threading.Lock()

    def record(self, adapter_id: str, latency_ms: float | None = None, error: bool = False) -> None:
        """One reply for `adapter_id` (served in latency_ms, or an error); ids the store does
        not know are not counted per adapter."""
        row = self._rows.get(adapter_id)
        if row is None:
            if adapter_id not in self.store.residency.counts and adapter_id != "base":
                return
            with self._lock:
                row = self._rows.setdefault(adapter_id, _Row())
        if error:
            row.errors += 1
        else:
            row.requests += 1
            row.add(latency_ms)

    def prune(self) -> None:
        """Drop the rows of ids whose files are gone."""
        with self._lock:
            for adapter_id in [a for a in self._rows if a != "base" and a not in self.store.residency.counts]:
                del self._rows[adapter_id]

    def histograms(self) -> dict[str, tuple[list[tuple[str, int]], float]]:
        """id -> its latency histogram (_Row.histogram), for ids that have a row."""
        with self._lock:
            mine = dict(self._rows)
        return {a: row.histogram() for a, row in mine.items()}

    def snapshot(self) -> dict:
        """{"adapters": {id: {requests, errors, p50_ms, p99_ms, loads, evictions, resident}}, "totals": {...}}"""
        rows, _ = self.store.listing()
        with self._lock:
            mine = dict(self._rows)
        out = {}
        for r in rows:
            a = r["id"]
            m = mine.get(a)
            p50, p99 = m.percentiles() if m is not None else (None, None)
            out[a] = {"requests": m.requests if m else 0, "errors": m.errors if m else 0, "p50_ms": p50, "p99_ms": p99,
                      "loads": r.get("loads", 0), "evictions": r.get("evictions", 0),
                      "resident": bool(r.get("resident")), "version": r.get("version")}
        totals = {"adapters": len(out), "resident": sum(1 for v in out.values() if v["resident"]),
                  "resident_mb": round(self.store.residency.resident_bytes() / 2**20, 2),
                  "loads": self.store.residency.loads, "evictions": self.store.residency.evictions,
                  "rejections": self.store.rejections,
                  "requests": sum(v["requests"] for v in out.values()),
                  "errors": sum(v["errors"] for v in out.values())}
        return {"adapters": out, "totals": totals}


def serve_prometheus(metrics: AdapterMetrics, port: int, replica_id: str, host: str = "127.0.0.1"):
    """Serve `metrics` at http://host:port/metrics in the Prometheus text format
    (prometheus-client's own server, on its own daemon thread); -> the server, to shut down."""
    from prometheus_client import CollectorRegistry, start_http_server
    from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

    class Collector:
        def collect(self):
            snap = metrics.snapshot()
            labels = ["replica", "adapter"]
            families = {
                "requests": CounterMetricFamily("tail_adapter_requests", "requests served", labels=labels),
                "errors": CounterMetricFamily("tail_adapter_errors", "error replies", labels=labels),
                "loads": CounterMetricFamily("tail_adapter_loads", "tensor loads from the file", labels=labels),
                "evictions": CounterMetricFamily("tail_adapter_evictions", "unloads by the LRU budget", labels=labels),
                "p50_ms": GaugeMetricFamily("tail_adapter_latency_p50_ms", "latency p50, last replies", labels=labels),
                "p99_ms": GaugeMetricFamily("tail_adapter_latency_p99_ms", "latency p99, last replies", labels=labels),
                "resident": GaugeMetricFamily("tail_adapter_resident", "1 while its tensors are loaded", labels=labels),
            }
            for adapter_id, row in snap["adapters"].items():
                for name, family in families.items():
                    value = row[name]
                    if value is not None:
                        family.add_metric([replica_id, adapter_id], float(value))
            yield from families.values()
            latency = HistogramMetricFamily("tail_adapter_latency_ms", "latency, receive to reply (ms)", labels=labels)
            for adapter_id, (buckets, total) in metrics.histograms().items():
                if adapter_id in snap["adapters"]:
                    latency.add_metric([replica_id, adapter_id], buckets, sum_value=total)
            yield latency
            totals = GaugeMetricFamily("tail_adapters_resident_mb", "resident adapter tensors (MiB)", labels=["replica"])
            totals.add_metric([replica_id], snap["totals"]["resident_mb"])
            yield totals

    registry = CollectorRegistry()
    registry.register(Collector())
    server, _ = start_http_server(port, addr=host, registry=registry)
    return server


class ServingStats:
    """The whole server's counters and a window of recent latencies, for the summary log and health."""

    def __init__(self, window: int = 4096):
        self.lock = threading.Lock()
        self.served = 0
        self.errors = 0
        self.batches = 0
        self.latencies_ms: deque[float] = deque(maxlen=window)
        self.batch_sizes: deque[int] = deque(maxlen=256)
        self.started = time.time()

    def record(self, latencies: list[float], errors: int, batch: int) -> None:
        with self.lock:
            self.served += len(latencies)
            self.errors += errors
            self.latencies_ms.extend(latencies)
            if batch:
                self.batches += 1
                self.batch_sizes.append(batch)

    def snapshot(self) -> dict:
        with self.lock:
            lat = list(self.latencies_ms)
            sizes = list(self.batch_sizes)
            out = {"served": self.served, "errors": self.errors, "batches": self.batches}
        p50, p99 = p50_p99(lat, 2)
        out.update(p50_ms=p50, p99_ms=p99,
                   mean_batch=round(sum(sizes) / len(sizes), 2) if sizes else None)
        return out
