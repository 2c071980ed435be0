"""tail-serve's process: one resident base, the adapter store, the batcher, the Zenoh endpoints.

Endpoints (namespace `tail` by default; see tail_client.protocol for the schema):
  <ns>/replica/<id>/act       queryable: ActRequest -> ActReply | ErrorReply (what PolicyClient uses)
  <ns>/act                    the same, declared complete: a plain get reaches one replica
  <ns>/replica/<id>/adapters, <ns>/adapters    queryable: the adapter listing (info; paged:
                              `?offset=N;limit=M`, at most LISTING_PAGE rows a reply)
  <ns>/replica/<id>/metrics,  <ns>/metrics     queryable: per-adapter metrics (info)
  <ns>/replica/<id>/health,   <ns>/health      queryable: status, counters, latency (info)
  <ns>/events                 publisher: adapter loaded / replaced / rejected / removed / evicted
  <ns>/alive/<id>             liveliness token while the replica serves
"""
from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from tail_client.protocol import ErrorReply, Keys, encode, encode_info, encoding_of

log = logging.getLogger("tail-serve")


@dataclass
class ServeConfig:
    base: Path
    adapters: Path
    preset: str | None = None            # when given, the base's config must match this preset
    dtype: str = "float32"               # "float32" | "bfloat16"
    namespace: str = "tail"
    port: int = 7447                     # names the socket: <run dir>/<port>.sock (tail_client.zenoh_config)
    connect: list[str] = field(default_factory=list)
    zenoh_config: str | None = None
    replica_id: str = ""
    max_adapters: int = 64
    max_adapter_mb: float = 2048.0
    max_batch: int = 16
    max_wait_ms: float = 5.0
    session_ttl_s: float = 300.0
    max_sessions: int = 1024             # each keeps up to 8 raw frames (~0.8 MB at 128 px)
    max_session_mb: float = 256.0        # all sessions' frames and tokens together
    max_adapter_file_mb: float = 256.0   # bigger files in the folder are rejected unread
    poll_ms: float = 150.0
    threads: int = 0                     # 0: all cores for a large base, cores - 1 for a small one
    naive: bool = False
    preload: bool = False
    summary_s: float = 10.0
    pins: list[str] = field(default_factory=list)   # adapter ids kept resident (loaded at start)
    load_timeout_ms: float = 2000.0      # longest a request waits for its adapter's load
    max_load_waiters: int = 256          # requests waiting for loads at once
    metrics_port: int = 0                # Prometheus text format on 127.0.0.1:PORT/metrics (0: off)
    step_graphs: int = 4                 # traced graphs of the steady one-session step kept, one per adapter layout (0: none)

    def __post_init__(self):
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"--dtype must be float32 or bfloat16, got {self.dtype!r}")
        if self.max_batch < 1 or self.max_adapters < 1:
            raise ValueError("--max-batch and --max-adapters must be >= 1")
        if self.max_session_mb <= 0 or self.max_adapter_file_mb <= 0 or self.max_sessions < 1:
            raise ValueError("--max-session-mb, --max-adapter-file-mb and --max-sessions must be > 0")
        if self.step_graphs < 0:
            raise ValueError(f"--step-graphs must be >= 0, got {self.step_graphs}")
        if self.load_timeout_ms <= 0 or self.max_load_waiters < 1:
            raise ValueError("--load-timeout-ms and --max-load-waiters must be > 0")
        if not 1 <= self.port <= 65535 or not 0 <= self.metrics_port <= 65535:
            raise ValueError(f"--port {self.port} / --metrics-port {self.metrics_port}: both are 1-65535 "
                             f"(--metrics-port 0: none)")
        if self.threads < 0 or not self.poll_ms >= 10:
            raise ValueError(f"--threads must be >= 0 and --poll-ms >= 10, got {self.threads} and {self.poll_ms}")
        try:
            Keys(self.namespace)
        except ValueError as exc:
            raise ValueError(f"--namespace: {exc}") from None
        if len(self.pins) > self.max_adapters:
            raise ValueError(f"{len(self.pins)} --pin ids but --max-adapters {self.max_adapters}: "
                             f"pinned adapters count against it")
        if not self.replica_id:
            self.replica_id = f"{os.uname().nodename.split('.')[0]}-{os.getpid()}-{uuid.uuid4().hex[:4]}"
        if any(c in self.replica_id for c in "/*$?# "):
            raise ValueError(f"--replica-id {self.replica_id!r} must be one plain key chunk (no / * $ ? # or spaces)")


def default_threads(model) -> int:
    """A small base gets one compute thread and leaves the other cores to Zenoh, message
    coding and co-located clients: with two, OpenMP's threads wait for each other whenever
    anything else preempts one, and throughput swings from run to run beside other work
    (docs/SERVING.md, Benchmark). A base as large as the paper's gets every core."""
    cores = os.cpu_count() or 2
    n_params = sum(p.numel() for p in model.parameters())
    return cores if n_params > 20e6 else max(1, cores - 1)


class StartupError(RuntimeError):
    """The server cannot start; str(err) is one line saying why and what to do."""


class Server:
    SHUTDOWN_GRACE_S = 0.3
    ACT_CHANNEL_SIZE = 4096
    LISTING_PAGE = 1000      # rows per adapters reply (~0.4 MB of JSON, under the 4 MiB message cap)

    def __init__(self, cfg: ServeConfig):
        self.cfg = cfg
        self.keys = Keys(cfg.namespace)
        self.session = None
        self._declared = []
        self._events_pub = None
        self._token = None
        self._stopped = threading.Event()
        self.started_at = time.time()
        self._prometheus = None
        from server.process.heap import HeapTrimmer

        self.heap = HeapTrimmer()

    # ---------------------------------------------------------------- start-up
    def load(self) -> None:
        """Everything that can fail before the network is touched."""
        import torch

        from policy.checkpoint import CheckpointError, load_base
        from toolbox.hardware import native_bf16
        from server.engine.engine import Engine
        from server.engine.naive import NaiveEngine
        from server.wire.sessions import SessionTable
        from server.wire.metrics import AdapterMetrics
        from server.store.store import AdapterRejected, AdapterStore, UnknownAdapter, safetensors_indexer, safetensors_loader
        from server.scheduling.waiting import WaitRoom

        cfg = self.cfg
        from tail_client.zenoh_config import ZenohConfigError, check_sockets, make_config, server_settings

        try:  # a bad Zenoh config file, or a socket folder not ours alone, fails before the (slow) model load
            settings = server_settings(cfg.port, cfg.connect, cfg.zenoh_config)
            make_config(settings)
            if not cfg.zenoh_config:
                check_sockets(settings.listen, settings.connect)
        except ZenohConfigError as exc:
            raise StartupError(str(exc)) from None
        if not cfg.adapters.is_dir():
            raise StartupError(f"adapter folder {cfg.adapters} does not exist (create it, or pass --adapters DIR)")
        if not cfg.base.exists():
            raise StartupError(f"base checkpoint {cfg.base} does not exist (make one with `tail-train init`)")
        if not cfg.base.is_file():
            raise StartupError(f"base checkpoint {cfg.base} is not a regular file (pass a base.safetensors)")
        try:
            model, fingerprint = load_base(cfg.base)
        except CheckpointError as exc:
            raise StartupError(f"base checkpoint {cfg.base} cannot be served: {exc}") from None
        self.threads = cfg.threads or default_threads(model)
        torch.set_num_threads(self.threads)
        if cfg.preset:
            from policy.config import preset

            if model.cfg != preset(cfg.preset):
                raise StartupError(f"base {cfg.base} was not built with --preset {cfg.preset} "
                                   f"(its config differs); drop --preset or pass the matching one")
        self.dtype = torch.bfloat16 if cfg.dtype == "bfloat16" else torch.float32
        if self.dtype == torch.bfloat16 and not native_bf16():
            log.warning("--dtype bfloat16 on a CPU without native bf16 (no AVX-512 BF16 / AMX): PyTorch emulates it "
                        "here, several times slower than float32 (a paper-preset step: 6.6x); serve float32")
        model = model.to(self.dtype).eval()
        model.requires_grad_(False)
        self.model, self.fingerprint = model, fingerprint
        self.store = AdapterStore(cfg.adapters, safetensors_loader(fingerprint, self.dtype, model.cfg), fingerprint,
                                  on_event=self._on_event, max_adapters=cfg.max_adapters,
                                  max_bytes=int(cfg.max_adapter_mb * 2**20), poll_s=cfg.poll_ms / 1000,
                                  max_file_bytes=int(cfg.max_adapter_file_mb * 2**20),
                                  indexer=safetensors_indexer(fingerprint, model.cfg), pins=tuple(cfg.pins),
                                  max_load_queue=cfg.max_load_waiters)
        found = self.store.initial_scan()
        for adapter_id in cfg.pins:
            try:
                self.store.load(adapter_id)
            except (UnknownAdapter, AdapterRejected) as exc:
                raise StartupError(f"--pin {adapter_id}: {exc}") from None
        if cfg.preload:
            for adapter_id in found[: cfg.max_adapters]:
                try:
                    self.store.load(adapter_id)
                except Exception:
                    pass  # already reported as a rejection event
        self.metrics = AdapterMetrics(self.store)
        self.sessions = SessionTable(context=model.cfg.context, ttl_s=cfg.session_ttl_s,
                                     max_sessions=cfg.max_sessions, max_bytes=int(cfg.max_session_mb * 2**20))
        engine_cls = NaiveEngine if cfg.naive else Engine
        # one residency: the engine's pool takes the store's caps and hands its slots back to it
        self.engine = engine_cls(model, self.dtype, residency=self.store.residency, step_graphs=cfg.step_graphs)
        self.store.prepare = self.engine.prepare
        from server.scheduling.batcher import Batcher

        self.batcher = Batcher(self.engine, self.store, self.sessions, cfg.replica_id,
                               max_batch=1 if cfg.naive else cfg.max_batch, max_wait_ms=cfg.max_wait_ms,
                               waiting=WaitRoom(cfg.max_load_waiters, cfg.load_timeout_ms / 1000),
                               metrics=self.metrics)
        log.info("base %s fingerprint %s, image %d, %s, %d torch thread(s); %d adapter file(s) in %s%s",
                 cfg.base, fingerprint[:16], model.cfg.image_size, cfg.dtype, self.threads, len(found), cfg.adapters,
                 " (naive mode: one request at a time, weights swapped per request)" if cfg.naive else "")

    def open(self) -> None:
        import zenoh

        from tail_client.zenoh_config import ZenohConfigError, open_session, server_settings, socket_in_use, socket_path

        cfg = self.cfg
        settings = server_settings(cfg.port, cfg.connect, cfg.zenoh_config)
        sock = socket_path(settings.listen[0])
        if not cfg.zenoh_config and socket_in_use(sock):
            raise StartupError(f"socket {sock} is already in use (another tail-serve with --port {cfg.port}?); "
                               f"pass --port N or stop the other process")
        if cfg.metrics_port:   # bound first: if it cannot be, nothing else is open yet
            from server.wire.metrics import serve_prometheus

            try:
                self._prometheus = serve_prometheus(self.metrics, cfg.metrics_port, cfg.replica_id)
            except (OSError, OverflowError) as exc:
                raise StartupError(f"--metrics-port {cfg.metrics_port}: {getattr(exc, 'strerror', None) or exc}; "
                                   f"pass another port") from None
        try:
            self.session = open_session(settings)
        except ZenohConfigError as exc:
            raise StartupError(str(exc)) from None
        rid, keys, s = cfg.replica_id, self.keys, self.session
        self._events_pub = s.declare_publisher(keys.events)
        # act queries wait in Zenoh's FIFO channels for the batcher (no Python callback per
        # request: see server.scheduling.batcher); when a channel is full Zenoh holds further arrivals back
        channels = []
        for key, complete in ((keys.replica(rid, "act"), False), (keys.act, True)):
            channels.append(s.declare_queryable(key, zenoh.handlers.FifoChannel(self.ACT_CHANNEL_SIZE), complete=complete))
        self._declared += channels
        self.batcher.attach(channels)
        for key, handler, complete in ((keys.replica(rid, "health"), self._on_health, False),
                                       (keys.health, self._on_health, False),
                                       (keys.replica(rid, "adapters"), self._on_adapters, False),
                                       (keys.adapters, self._on_adapters, False),
                                       (keys.replica(rid, "metrics"), self._on_metrics, False),
                                       (keys.metrics, self._on_metrics, False)):
            self._declared.append(s.declare_queryable(key, handler, complete=complete))
        self.store.start()
        self._token = s.liveliness().declare_token(keys.alive(rid))
        where = cfg.zenoh_config or settings.listen[0]
        log.info("serving replica %s on %s, namespace %s", rid, where, keys.ns)

    # ---------------------------------------------------------------- handlers (Zenoh threads: no blocking)
    def _reply_info(self, query, data: dict) -> None:
        try:
            payload = encode_info(data)
            query.reply(query.key_expr, payload, encoding=encoding_of(payload))
        except Exception as exc:
            try:
                payload = encode(ErrorReply("internal", f"cannot encode reply: {exc}"))
                query.reply(query.key_expr, payload, encoding=encoding_of(payload))
            except Exception:
                pass
        finally:
            query.drop()

    STALLED_S = 10.0

    def health(self) -> dict:
        """status: ok, draining, or stalled (the serving loop has not gone round for STALLED_S)."""
        idle = time.monotonic() - self.batcher.turned
        status = "draining" if self._stopped.is_set() else "stalled" if idle > self.STALLED_S else "ok"
        return {"status": status, "loop_idle_s": round(idle, 2), "replica_id": self.cfg.replica_id,
                "base_fingerprint": self.fingerprint, "dtype": self.cfg.dtype, "naive": self.cfg.naive, "threads": self.threads,
                "image_size": self.model.cfg.image_size, "context": self.model.cfg.context,
                "uptime_s": round(time.time() - self.started_at, 1), "queue": len(self.batcher.queue),
                "sessions": len(self.sessions), "session_mb": round(self.sessions.nbytes / 2**20, 2),
                "sessions_evicted": self.sessions.evicted, "adapters_resident": self.store.residency.resident_count(),
                "adapters": len(self.store.residency.counts), "adapter_loads": self.store.residency.loads,
                "adapter_evictions": self.store.residency.evictions, "waiting_for_load": len(self.batcher.waiting),
                "load_queue": self.store.loads.queued(),
                "adapter_mb": round(self.store.residency.resident_bytes() / 2**20, 1),
                **{f"engine_{k}": v for k, v in self.engine.forms.cache_bytes().items()},
                "pool_builds": self.engine.forms.pool_builds, "rows_apart": self.engine.rows_apart,
                **self.engine.graph_stats(),
                "rejections": self.store.rejections, "heap_trims": self.heap.trims,
                "heap_trim_ms": round(self.heap.last_ms, 2), **self.batcher.stats.snapshot()}

    def _on_health(self, query) -> None:
        self._reply_info(query, self.health())

    def _on_adapters(self, query) -> None:
        try:
            params = query.parameters
            offset = max(0, int(params.get("offset") or 0))
            limit = min(self.LISTING_PAGE, max(1, int(params.get("limit") or self.LISTING_PAGE)))
        except (ValueError, TypeError):
            payload = encode(ErrorReply("bad_request", "adapters takes ?offset=N;limit=M (integers)"))
            query.reply(query.key_expr, payload, encoding=encoding_of(payload))
            query.drop()
            return
        rows, total = self.store.listing(offset, limit)
        following = offset + len(rows)
        self._reply_info(query, {"replica_id": self.cfg.replica_id, "base_fingerprint": self.fingerprint,
                                 "adapters": rows, "total": total, "offset": offset,
                                 "next_offset": following if following < total else None})

    def _on_metrics(self, query) -> None:
        """Per-adapter metrics and the adapter loads' summary; `?loads=N`: also the last N loads
        (asked for, started, ended: time.monotonic() ms), at most the loader's RECORDS."""
        try:
            last = min(self.store.loads.RECORDS, max(0, int(query.parameters.get("loads") or 0)))
        except (ValueError, TypeError):
            payload = encode(ErrorReply("bad_request", "metrics takes ?loads=N (an integer)"))
            query.reply(query.key_expr, payload, encoding=encoding_of(payload))
            query.drop()
            return
        data = {"replica_id": self.cfg.replica_id, **self.metrics.snapshot(), "loads": self.store.loads.summary()}
        if last:
            data["load_records"] = self.store.loads.records(last)
        self._reply_info(query, data)

    def _on_event(self, event: dict) -> None:
        event = {"time": round(time.time(), 3), "replica_id": self.cfg.replica_id, **event}
        level = logging.WARNING if event["event"] in ("rejected", "quarantined", "watcher_error") else logging.INFO
        log.log(level, "adapter %s %s", event.get("adapter_id", ""), event["event"],
                extra={"fields": {k: v for k, v in event.items() if k not in ("time",)}})
        if self._events_pub is not None:
            try:
                payload = encode_info(event)
                self._events_pub.put(payload, encoding=encoding_of(payload))
            except Exception as exc:
                log.debug("event publish failed: %s", exc)

    # ---------------------------------------------------------------- running and stopping
    def serve_forever(self) -> None:
        """Serve on this thread (the main one: see server.scheduling.batcher) until request_stop()."""
        last, last_served = time.monotonic(), 0

        def summary() -> None:
            nonlocal last, last_served
            self.metrics.prune()
            residency = self.store.residency
            self.heap.maybe(residency.loads + residency.evictions + self.sessions.evicted + self.sessions.expired)
            if time.monotonic() - last < self.cfg.summary_s:
                return
            snap = self.batcher.stats.snapshot()
            rate = (snap["served"] - last_served) / (time.monotonic() - last)
            last, last_served = time.monotonic(), snap["served"]
            log.info("summary %.1f req/s, p50 %s ms, p99 %s ms, mean batch %s, %d adapters resident, %d sessions",
                     rate, snap["p50_ms"], snap["p99_ms"], snap["mean_batch"], self.store.residency.resident_count(),
                     len(self.sessions), extra={"fields": {"requests_per_s": round(rate, 2), **snap,
                                                           "adapters_resident": self.store.residency.resident_count()}})

        self.batcher.serve(until=self._stopped, tick=summary)

    def request_stop(self) -> None:
        self._stopped.set()

    def close(self) -> None:
        """Drain in-flight requests, then undeclare everything and close the Zenoh session."""
        self._stopped.set()
        if self._token is not None:
            self._token.undeclare()          # clients stop choosing this replica first
        if hasattr(self, "batcher"):
            left = self.batcher.drain()
            if left:
                log.warning("%d queued request(s) answered shutting_down (drain timed out)", left)
            if self.session is not None:
                # the key stays declared a moment longer (arrivals get `shutting_down`, which
                # clients retry elsewhere) so that clients see the token go before the key does;
                # otherwise a get in that gap finds nothing and waits out its timeout
                self.batcher.refuse(self.SHUTDOWN_GRACE_S)
        if hasattr(self, "store"):
            self.store.stop()
        if self._prometheus is not None:
            self._prometheus.shutdown()
            self._prometheus = None
        if hasattr(self, "batcher"):
            self.batcher.drain(timeout_s=0.0)   # anything that slipped in meanwhile
            self.batcher.attach([])             # the channels go with their queryables
        for q in self._declared:
            try:
                q.undeclare()
            except Exception:
                pass
        if self.session is not None:
            self.session.close()
            self.session = None
            log.info("stopped")


class TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        line = f"{time.strftime('%H:%M:%S', time.localtime(record.created))} tail-serve {record.levelname.lower()}: " \
               f"{record.getMessage()}"
        fields = getattr(record, "fields", None)
        if fields and record.getMessage().startswith("adapter "):
            detail = fields.get("reason") or fields.get("version")
            if detail is not None:
                line += f" ({'version ' if 'reason' not in fields else ''}{detail})"
        return line
