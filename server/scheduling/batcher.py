"""The loop that turns queued act queries into batched forward passes and replies.

Act queries wait in Zenoh's own FIFO channels (one per act key) until this loop, on
tail-serve's main thread, takes them: no Python callback runs per request. Callbacks would
take the GIL from the compute thread for every arrival, and each handoff costs the forward
pass a thread wake-up. torch's OpenMP regions entered from a second Python thread also run
slower than from the main thread, so compute stays on the main thread too (the figures:
docs/SERVING.md, Benchmark).

Between batches the loop polls the channels: every 50 us while requests are coming (the
thread's timer slack is cut to 10 us so such sleeps are that short, and a request is seen
as soon as a callback would see it), every 1 ms after IDLE_AFTER_S without any (a 10 Hz
robot's steps are seen within 1 ms), every 5 ms after ASLEEP_AFTER_S (the first request
after a quiet second waits up to 5 ms to be seen), so that an idle tail-serve costs little
CPU.

A batch takes whatever is already queued (up to --max-batch), then waits (at most
--max-wait-ms) only for sessions whose next step is due any moment: clients that answered
their previous reply within Arrivals.PROMPT_S. A lone client, or robots stepping at 10 Hz,
pay no batching delay, while closed-loop clients fill larger batches than a fixed wait
gives. `server_ms` and `queue_ms` in replies count from when the loop took the request off
its channel.

Every request gets exactly one reply: an ActReply, or an ErrorReply that says what was
wrong. A failure decoding, validating or computing one request is that request's error
reply and nothing else's (server.scheduling.isolation re-runs a failed batch apart); an action with
NaN or inf is answered `non_finite_action`, never sent. A request whose session already
has a step in the current batch waits for the next batch (its previous step must be
committed first).

A request for an adapter that is not resident does not hold up the batch: its load is
queued on the loader (server.store.loader) as soon as the request is taken in, and the request
waits in a bounded room (server.scheduling.waiting) until the load ends (`overloaded` past
--max-load-waiters; past --load-timeout-ms, `adapter_loading` with when to retry unless the
load progresses, up to twice that). The loop takes requests in
between batches and also between the stages of one (Engine.between_stages), so a load
starts within a few milliseconds of its request's arrival, while the batch in flight runs
on. Requests whose load has ended are older than anything queued: they are served next,
in a batch of their own (one such row takes ~6 ms on the small preset here, where joining
the next mixed batch of 4 made it wait for all of that batch's ~19), and a batch of
younger requests gives the load in flight for the oldest one up to --max-wait-ms to end
first (`_await_load`).
"""
from __future__ import annotations

import logging
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from server.scheduling.arrivals import Arrivals
from server.engine.engine import Engine, Work
from server.scheduling.isolation import run_isolated
from server.wire.metrics import ServingStats
from server.wire.sessions import Frame, SessionTable, StepError
from server.store.store import AdapterRejected, AdapterStore, LoadQueueFull, UnknownAdapter
from server.scheduling.waiting import WaitRoom
from tail_client.protocol import ActReply, ActRequest, ErrorReply, ProtocolError, decode, encode, encoding_of

log = logging.getLogger("tail-serve")


@dataclass
class Pending:
    query: object                # zenoh.Query (reply + drop)
    request: ActRequest
    received: float              # time.perf_counter() when taken off the channel
    deadline: float | None = None  # while its adapter loads: when it stops waiting (perf_counter)


@dataclass
class _Ready:
    pending: Pending
    work: Work

    @property
    def request(self) -> ActRequest:
        return self.pending.request


def _fine_sleeps(slack_ns: int = 10_000) -> None:
    """Let this thread's short sleeps end on time (Linux's default timer slack adds 50 us)."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(29, slack_ns, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


_PARKED = object()   # _validate's answer for a request now waiting for its adapter's load


class Batcher:
    def __init__(self, engine: Engine, store: AdapterStore, sessions: SessionTable, replica_id: str,
                 max_batch: int = 16, max_wait_ms: float = 5.0, queue_size: int = 1024,
                 waiting: WaitRoom | None = None, metrics=None):
        self.engine = engine
        self.store = store
        self.sessions = sessions
        self.replica_id = replica_id
        self.max_batch = max_batch
        self.max_wait_s = max_wait_ms / 1000.0
        self.image_size = engine.cfg.image_size
        self.queue_size = queue_size
        self.queue: deque[Pending] = deque()      # taken off the channels, not yet in a batch
        self._sources: list = []                  # objects with try_recv() -> query | None
        self._last_arrival = 0.0
        self._polled_at = 0.0                     # when the channels were last looked at
        self.stats = ServingStats()
        self._carry: deque[Pending] = deque()    # deferred to the next batch (same session twice)
        self._released: deque[Pending] = deque()  # their adapter's load ended: served next
        self.arrivals = Arrivals()
        self._stop = threading.Event()
        self.turned = time.monotonic()            # when the serving loop last went round (health)
        self.waiting = waiting if waiting is not None else WaitRoom()
        self.metrics = metrics                    # server.wire.metrics.AdapterMetrics, or None
        if store is not None:
            store.on_loaded = self.waiting.wake
        engine.between_stages = self._take_in

    # ---------------------------------------------------------------- intake
    POLL_BUSY_S = 0.00005
    POLL_IDLE_S = 0.001
    POLL_ASLEEP_S = 0.005
    IDLE_AFTER_S = 0.05
    ASLEEP_AFTER_S = 1.0

    def attach(self, sources: list) -> None:
        """Take act queries from these channels (zenoh queryables with a FifoChannel handler)."""
        self._sources = list(sources)

    def submit(self, query, arrived_after: float | None = None) -> None:
        """Queue one act query; a malformed one, one past queue_size, or any while stopping
        is answered at once. arrived_after: when its channel was last found empty."""
        now = time.perf_counter()
        self._last_arrival = now
        try:
            request = decode(query.payload.to_bytes() if query.payload is not None else b"", ActRequest)
        except Exception as exc:  # decode raises ProtocolError for anything a peer can send
            self._reply_error(query, ErrorReply("bad_request", str(exc) if isinstance(exc, ProtocolError)
                                                else f"undecodable request ({type(exc).__name__})"))
            self.stats.record([], 1, 0)
            return
        self.arrivals.arrived(request.session_id, now if arrived_after is None else arrived_after)
        if self._stop.is_set():
            self._reply_error(query, ErrorReply("shutting_down", "tail-serve is shutting down; try another replica"))
        elif len(self.queue) >= self.queue_size:
            self._reply_error(query, ErrorReply("overloaded", f"request queue full ({self.queue_size}); retry later"))
        else:
            pending = Pending(query, request, now)
            if self.store is not None and self.store.prefetch(request.adapter_id):
                deadline = now + self.waiting.timeout_s
                if self.waiting.park(request.adapter_id, pending, deadline):
                    pending.deadline = deadline
                    return
            self.queue.append(pending)   # (a full waiting room: its validation answers `overloaded`)

    def _take_in(self) -> None:
        """Between a batch's stages: what arrived meanwhile is queued, its loads started."""
        try:
            self.poll()
        except Exception:  # intake must not fail the batch in flight
            log.exception("taking in requests during a batch failed")

    def poll(self) -> int:
        """Move every query waiting in the channels to the queue; -> how many arrived."""
        n, since = 0, self._polled_at
        self._polled_at = time.perf_counter()
        for source in self._sources:
            while (query := source.try_recv()) is not None:
                self.submit(query, arrived_after=since)
                n += 1
        return n

    def _next(self, deadline: float, released: bool = True) -> Pending | None:
        """The next request (one whose adapter's load ended first, unless not `released`, then
        the oldest queued), polling the channels until `deadline` (perf_counter)."""
        while True:
            if self.waiting.woken.is_set():
                self._released.extend(self.waiting.released())
            if released and self._released:
                return self._released.popleft()
            if not self.queue:
                self.poll()          # (what it answers at once, e.g. while stopping, is not queued)
            if self.queue:
                return self.queue.popleft()
            now = time.perf_counter()
            if now >= deadline:
                return None
            quiet = now - self._last_arrival
            pause = (self.POLL_BUSY_S if quiet < self.IDLE_AFTER_S else
                     self.POLL_IDLE_S if quiet < self.ASLEEP_AFTER_S else self.POLL_ASLEEP_S)
            time.sleep(min(deadline - now, pause))

    # ---------------------------------------------------------------- the loop
    def serve(self, until: threading.Event, tick=None, tick_s: float = 1.0) -> None:
        """Run batches in the calling thread until `until` is set; `tick()` about every
        `tick_s` (housekeeping: session expiry here, the caller's summary log)."""
        _fine_sleeps()
        # the loader and watcher threads run Python too: a 1 ms switch interval (not 5 ms)
        # bounds how long this loop waits for the GIL when one of them holds it
        sys.setswitchinterval(0.001)
        last_tick = time.monotonic()
        while not until.is_set():
            self.turned = time.monotonic()
            try:
                self._expire_waiting()
                batch = self._collect(wait_s=0.1)
                if batch:
                    self._process(batch)
            except Exception:  # a bug here must not stop serving (each request's own failures are
                log.exception("batch loop failed")   # answered inside _process already)
            if time.monotonic() - last_tick >= tick_s:
                try:
                    self.sessions.expire()
                    self.arrivals.forget(time.perf_counter())
                    if tick is not None:
                        tick()
                except Exception:  # housekeeping must not stop serving
                    log.exception("housekeeping failed")
                last_tick = time.monotonic()

    def drain(self, timeout_s: float = 10.0) -> int:
        """Refuse new work, then finish what is queued (in the calling thread); -> requests left."""
        self.poll()  # what arrived before the stop is served
        self._stop.set()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            batch = self._collect(wait_s=0.0)
            if not batch:
                break
            self._process(batch)
        for pending in self.waiting.take_all():
            self._reply_error(pending.query, ErrorReply("shutting_down", "tail-serve stopped while this "
                                                        "request's adapter was loading", pending.request.session_id,
                                                        pending.request.step))
        self.queue.extendleft(reversed(self._released))
        self._released.clear()
        left = len(self.queue) + len(self._carry)
        while self._carry or self.queue:  # past the deadline: every request still gets its one reply
            pending = self._carry.popleft() if self._carry else self.queue.popleft()
            self._reply_error(pending.query,
                              ErrorReply("shutting_down", "tail-serve stopped before serving this request"))
        return left

    def refuse(self, seconds: float) -> None:
        """For `seconds`, answer every arrival `shutting_down` (after drain: see Server.close)."""
        deadline = time.perf_counter() + seconds
        while self._next(deadline) is not None:
            pass  # (nothing is queued once stopping: submit() answers each arrival)

    def _collect(self, wait_s: float) -> list[Pending]:
        batch = [self._carry.popleft() for _ in range(min(len(self._carry), self.max_batch))]
        if not batch:
            self._await_load()
            first = self._next(time.perf_counter() + wait_s)
            if first is None:
                return []
            batch.append(first)
            if first.deadline is not None:   # it waited for its load: a batch of such requests only
                while len(batch) < self.max_batch and self._released:
                    batch.append(self._released.popleft())
                return batch
        self.poll()
        while len(batch) < self.max_batch and self.queue:
            batch.append(self.queue.popleft())
        # then wait only for sessions whose next step is due any moment (see Arrivals)
        wait_until = time.perf_counter() + self.max_wait_s
        while (len(batch) < self.max_batch and not self._stop.is_set()
               and self.arrivals.awaited(time.perf_counter())):
            pending = self._next(min(wait_until, time.perf_counter() + self.POLL_BUSY_S), released=False)
            if pending is not None:
                batch.append(pending)
            elif time.perf_counter() >= wait_until:
                break
        return batch

    def _await_load(self) -> None:
        """When the oldest request is one waiting for the load in flight, give that load up to
        --max-wait-ms to end before a batch of younger requests starts (and makes it wait for
        that whole batch): the request that came first is served first."""
        if self.store is None or self._released or self._stop.is_set():
            return
        waiting = [(since, a) for a in self.store.loads.in_flight() if (since := self.waiting.oldest(a)) is not None]
        if not waiting:
            return
        since, loading = min(waiting)
        self.poll()
        if self.queue and self.queue[0].received < since:
            return
        deadline = time.perf_counter() + self.max_wait_s
        while not self.waiting.woken.is_set() and loading in self.store.loads.in_flight() \
                and time.perf_counter() < deadline:
            time.sleep(self.POLL_BUSY_S)
            self.poll()

    def _process(self, batch: list[Pending]) -> None:
        ready, errors, in_batch = [], 0, set()
        for pending in batch:
            request = pending.request
            if request.session_id in in_batch:
                self._carry.append(pending)
                continue
            try:
                item = self._validate(pending, request)
            except Exception as exc:  # a bug must cost this request only
                log.exception("validating a request failed")
                item = self._reply_error(pending.query, ErrorReply(
                    "internal", f"validation failed: {type(exc).__name__}: {exc}", request.session_id, request.step))
            if item is _PARKED:
                continue
            if item is None:
                errors += 1
                self._count(request.adapter_id, error=True)
                continue
            in_batch.add(request.session_id)
            ready.append(item)
        if ready:
            self._compute(ready)
        self.stats.record([], errors, 0)

    def _validate(self, pending: Pending, req: ActRequest) -> _Ready | None:
        def fail(code: str, message: str) -> None:
            self._reply_error(pending.query, ErrorReply(code, message, req.session_id, req.step))

        h, w = req.images.shape[1:3]
        if (h, w) != (self.image_size, self.image_size):
            return fail("bad_request", f"images are {h}x{w}; this server's base takes "
                                       f"{self.image_size}x{self.image_size} (2, H, W, 3) uint8")
        try:
            session = self.sessions.check(req.session_id, req.step, req.reset)
        except StepError as exc:
            return fail("bad_step", str(exc))
        try:
            entry = self.store.resolve_resident(req.adapter_id)
        except UnknownAdapter as exc:
            return fail("unknown_adapter", str(exc))
        except AdapterRejected as exc:
            return fail("adapter_invalid", str(exc))
        except LoadQueueFull as exc:
            return fail("overloaded", str(exc))
        if entry is None:   # loading on the loader thread: wait for it, off this batch
            if pending.deadline is None:
                pending.deadline = pending.received + self.waiting.timeout_s
            if not self.waiting.park(req.adapter_id, pending, pending.deadline):
                return fail("overloaded", f"{self.waiting.max_waiting} requests are waiting for adapter "
                                          f"loads (--max-load-waiters); retry later")
            return _PARKED
        key = (entry.adapter_id, entry.version, req.instruction)
        frames, tokens = self.sessions.history(session, key)
        frame = Frame(req.images.copy(), req.state.copy())   # not a view pinning the whole message
        return _Ready(pending, Work(entry, req.session_id, req.step, req.instruction, frame, frames, tokens))

    def _expire_waiting(self) -> None:
        """Requests past --load-timeout-ms (server.scheduling.waiting.WaitRoom.overdue): those whose load has
        ended look their adapter up again; those not waiting on are answered adapter_loading."""
        again, answer = self.waiting.overdue(time.perf_counter(), self.store.loads if self.store else None)
        self._released.extend(again)
        for pending, retry_ms, why in answer:
            req = pending.request
            self._reply_error(pending.query, ErrorReply(
                "adapter_loading", f"adapter {req.adapter_id!r} {why}; retry in {retry_ms} ms",
                req.session_id, req.step, retry_after_ms=retry_ms))
            self.stats.record([], 1, 0)
            self._count(req.adapter_id, error=True)

    def _count(self, adapter_id: str, latency_ms: float | None = None, error: bool = False) -> None:
        if self.metrics is not None:
            self.metrics.record(adapter_id, latency_ms, error)

    def _compute(self, ready: list[_Ready]) -> None:
        # rows grouped by adapter: the same mix then has the same row layout, so the
        # engine's stacked per-row weights are reused from batch to batch
        ready.sort(key=lambda r: (r.work.entry.adapter_id, r.work.entry.version))
        start = time.perf_counter()
        outcomes = run_isolated(self.engine, self.store, [r.work for r in ready])
        compute_ms = (time.perf_counter() - start) * 1000
        latencies, errors = [], 0
        for r, outcome in zip(ready, outcomes):
            req = r.request
            if isinstance(outcome, ErrorReply):
                self._reply_error(r.pending.query, outcome)
                errors += 1
                self._count(req.adapter_id, error=True)
                continue
            try:
                data = self._encode_reply(r, outcome, start, compute_ms, len(ready))
            except Exception as exc:
                self._reply_error(r.pending.query, ErrorReply("internal", f"cannot encode the reply: {exc}",
                                                              req.session_id, req.step))
                errors += 1
                self._count(req.adapter_id, error=True)
                continue
            if data is None:
                self._reply_error(r.pending.query, ErrorReply(
                    "non_finite_action", f"the policy's action for this observation is not finite "
                                         f"({outcome.action.tolist()}); check the state and images sent",
                    req.session_id, req.step))
                errors += 1
                self._count(req.adapter_id, error=True)
                continue
            self.sessions.commit(req.session_id, req.step, r.work.key, outcome.tokens, outcome.frames)
            self._reply(r.pending.query, data)
            self.arrivals.replied(req.session_id, time.perf_counter())
            latencies.append((time.perf_counter() - r.pending.received) * 1000)
            self._count(req.adapter_id, latencies[-1])
        self.stats.record(latencies, errors, len(ready))

    def _encode_reply(self, r: _Ready, result, start: float, compute_ms: float, batch: int) -> bytes | None:
        """The reply's bytes, or None when the action holds NaN or inf (never sent to a robot)."""
        if not np.isfinite(result.action).all():
            return None
        req, entry = r.request, r.work.entry
        reply = ActReply(action=result.action, adapter_id=entry.adapter_id, adapter_version=entry.version,
                         session_id=req.session_id, step=req.step, client_time_ns=req.client_time_ns,
                         server_ms=(time.perf_counter() - r.pending.received) * 1000,
                         queue_ms=(start - r.pending.received) * 1000, compute_ms=compute_ms,
                         batch_size=batch, replica_id=self.replica_id)
        return encode(reply)

    # ---------------------------------------------------------------- replies
    def _reply(self, query, data: bytes) -> None:
        try:
            query.reply(query.key_expr, data, encoding=encoding_of(data))
        except Exception as exc:  # the querier may have gone away; nothing to do but log
            log.debug("reply failed: %s", exc)
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def _reply_error(self, query, error: ErrorReply) -> None:
        self._reply(query, encode(error))
