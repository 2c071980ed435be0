"""The client side of `tail-serve`: what a robot, `tail-sim` and `tail-bench serve` talk to it with.

PolicyClient sends one request at a time. It watches the replicas' liveliness tokens
(``<ns>/alive/<replica>``) and sends each request to one live replica's own key
(``<ns>/replica/<id>/act``), so replicas share the load instead of all computing every
request. A session id always maps to the same replica while that replica lives (rendezvous
hashing), because the server keeps per-session frame history.

    with PolicyClient("tail") as client:            # dials tail-serve's socket (tail_client.zenoh_config.local_endpoint)
        client.wait_for_replicas()
        reply = client.act(ActRequest(adapter_id="spatial", session_id="ep0", step=0, ...))
        reply.action, reply.adapter_version

PolicySession drives a robot's episodes through a PolicyClient, step by step: retries with
backoff, the session replayed on a server that came back, a fallback adapter while the asked
one is not served, and each adapter's version watched (see its docstring).

Imports torch nowhere; needs only numpy and eclipse-zenoh.
"""
from __future__ import annotations

import hashlib
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from tail_client.context import ContextWindow
from tail_client.protocol import (ActReply, ActRequest, ErrorReply, Keys, ProtocolError, decode, decode_info,
                                  encode, encoding_of)
from tail_client.zenoh_config import ZenohSettings, client_settings, open_session


def find_adapter(page: dict, adapter_id: str) -> dict | None:
    """adapter_id's row in one `<ns>/adapters` reply (`{"adapters": [{"id", "version", ...}],
    ...}`, the one shape tail-serve sends), None when the page does not list it."""
    return next((row for row in page["adapters"] if row["id"] == adapter_id), None)


def listed_ids(page: dict) -> list[str]:
    """The adapter ids one `<ns>/adapters` reply lists, in its order (sorted by id)."""
    return [row["id"] for row in page["adapters"]]


class PolicyError(RuntimeError):
    """The server answered with an error, or nobody answered in time."""

    def __init__(self, code: str, message: str, retry_after_s: float | None = None):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.retry_after_s = retry_after_s   # the server's word on when to ask again (adapter_loading)


class PolicyClient:
    def __init__(self, namespace: str = "tail", settings: ZenohSettings | None = None,
                 timeout_s: float = 5.0):
        import zenoh

        self._zenoh = zenoh
        self.keys = Keys(namespace)
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._replicas: set[str] = set()
        self.session = open_session(settings or client_settings())
        try:
            self._alive_sub = self.session.liveliness().declare_subscriber(
                self.keys.alive_any, self._on_alive, history=True)
        except Exception:
            self.session.close()
            raise

    # -------------------------------------------------------------- replicas
    def _on_alive(self, sample) -> None:
        replica = self.keys.replica_from_alive(str(sample.key_expr))
        with self._lock:
            if sample.kind == self._zenoh.SampleKind.PUT:
                self._replicas.add(replica)
            else:
                self._replicas.discard(replica)

    def replicas(self) -> list[str]:
        with self._lock:
            return sorted(self._replicas)

    def wait_for_replicas(self, count: int = 1, timeout_s: float = 10.0) -> list[str]:
        deadline = time.monotonic() + timeout_s
        while len(self.replicas()) < count:
            if time.monotonic() > deadline:
                raise PolicyError("timeout", f"{len(self.replicas())} of {count} tail-serve replicas alive "
                                             f"under {self.keys.alive_any} after {timeout_s:.0f} s; is tail-serve running?")
            time.sleep(0.02)
        return self.replicas()

    def pick_replica(self, session_id: str) -> str:
        """Rendezvous hash: stable per session, spread across sessions, moves only if its replica dies."""
        live = self.replicas()
        if not live:
            raise PolicyError("no_replica", f"no live tail-serve replica under {self.keys.alive_any}")
        return max(live, key=lambda r: hashlib.blake2b(f"{r}|{session_id}".encode(), digest_size=8).digest())

    # -------------------------------------------------------------- calls
    def _get(self, key: str, payload: bytes | None, timeout_s: float | None) -> bytes:
        timeout = self.timeout_s if timeout_s is None else timeout_s
        start = time.monotonic()
        replies = (self.session.get(key, timeout=timeout) if payload is None else
                   self.session.get(key, payload=payload, encoding=encoding_of(payload), timeout=timeout))
        for reply in replies:
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            # tail-serve answers errors as TAIL messages in ok replies; an err reply is
            # Zenoh's own (its query timeout, say), not a message of ours
            text = " ".join(bytes(reply.err.payload.to_bytes()).decode("utf-8", "replace").split())[:200]
            code = "timeout" if "timeout" in text.lower() else "zenoh_error"
            raise PolicyError(code, f"zenoh error reply on {key} after {time.monotonic() - start:.2f} s: "
                                    f"{text or 'no text'}")
        waited = time.monotonic() - start
        if waited < 0.9 * timeout:  # code stays "timeout" (retryable); the text says what happened
            raise PolicyError("timeout", f"no reply on {key} after {waited:.2f} s: nothing serves that key now "
                                         f"(replica stopped?)")
        raise PolicyError("timeout", f"no reply on {key} within {timeout:.1f} s")

    def act(self, request: ActRequest, replica: str | None = None, timeout_s: float | None = None) -> ActReply:
        """Send one observation, get the action; raises PolicyError on an error reply or timeout."""
        replica = replica or self.pick_replica(request.session_id)
        data = self._get(self.keys.replica(replica, "act"), encode(request), timeout_s)
        try:
            msg = decode(data, (ActReply, ErrorReply))
        except ProtocolError as exc:
            raise PolicyError("bad_reply", f"undecodable reply from replica {replica}: {exc}") from None
        if isinstance(msg, ErrorReply):
            raise PolicyError(msg.code, msg.message,
                              None if msg.retry_after_ms is None else msg.retry_after_ms / 1000)
        return msg

    def act_raw(self, payload: bytes, replica: str, timeout_s: float | None = None) -> bytes:
        """Send arbitrary bytes to a replica's act key (tests of malformed input use this)."""
        return self._get(self.keys.replica(replica, "act"), payload, timeout_s)

    def _info(self, endpoint: str, replica: str | None, timeout_s: float | None) -> dict:
        replica = replica or self.pick_replica("")
        data = self._get(self.keys.replica(replica, endpoint), None, timeout_s)
        try:
            return decode_info(data)
        except ProtocolError as exc:
            raise PolicyError("bad_reply", f"{endpoint} reply from replica {replica}: {exc}") from None

    def health(self, replica: str | None = None, timeout_s: float | None = None) -> dict:
        return self._info("health", replica, timeout_s)

    def adapters(self, replica: str | None = None, timeout_s: float | None = None, offset: int = 0,
                 limit: int | None = None) -> dict:
        """One page of the adapter listing ("adapters", "total", "next_offset": None on the last page)."""
        query = f"adapters?offset={int(offset)}" + (f";limit={int(limit)}" if limit else "")
        return self._info(query, replica, timeout_s)

    def all_adapters(self, replica: str | None = None, timeout_s: float | None = None,
                     page_rows: int | None = None) -> list[dict]:
        """Every row of the listing, page after page (`page_rows` a page, default the
        server's), from one replica."""
        replica = replica or self.pick_replica("")
        rows, offset = [], 0
        while offset is not None:
            page = self.adapters(replica, timeout_s, offset, page_rows)
            rows += page["adapters"]
            offset = page.get("next_offset")
        return rows

    def metrics(self, replica: str | None = None, timeout_s: float | None = None, loads: int = 0) -> dict:
        """Per-adapter requests, errors, p50/p99, loads, evictions ("adapters", "totals"), the
        adapter loads' summary ("loads"); loads=N: also the last N loads' records ("load_records")."""
        return self._info(f"metrics?loads={int(loads)}" if loads else "metrics", replica, timeout_s)

    def subscribe_events(self, callback) -> object:
        """callback(dict) for every adapter event; keep the returned subscriber alive."""
        def on_sample(sample):
            try:
                callback(decode_info(sample.payload.to_bytes()))
            except ProtocolError:
                pass  # an event we cannot read is not worth crashing a Zenoh thread
        return self.session.declare_subscriber(self.keys.events, on_sample)

    # -------------------------------------------------------------- lifetime
    def close(self) -> None:
        try:
            self._alive_sub.undeclare()
        except Exception:
            pass
        self.session.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------ episodes

# PolicyError codes worth retrying: nobody answered, the replica is busy or draining, or the
# adapter's tensors are still loading (then after the reply's retry_after_ms).
RETRYABLE_CODES = ("timeout", "no_replica", "overloaded", "shutting_down", "adapter_loading")
DEFAULT_CONTEXT = 8  # steps of context tail-serve keeps per session until its health says (PolicyConfig.context)


class ServerAbsent(RuntimeError):
    """No tail-serve answered at start (one-line message)."""


class ServerGone(RuntimeError):
    """The server stopped answering mid-episode and retries ran out."""


class ServerRejected(RuntimeError):
    """The server answered with an error reply."""


class AdapterUnavailable(ServerRejected):
    """The server does not serve the adapter (unknown id, or its file was rejected)."""


@dataclass
class RetryConfig:
    # tries per step, the first one included; the default's waits (15.75 s) outlast a tail-serve
    # restart (~5 s to start + loading the base): 6 tries (5.75 s) lost episodes that 12 kept
    attempts: int = 11
    backoff_s: float = 0.25    # wait before the first retry, doubled each time
    max_backoff_s: float = 2.0

    def total_wait_s(self) -> float:
        """Seconds slept between the tries of one step (each try's own timeout comes on top)."""
        return sum(min(self.backoff_s * 2 ** k, self.max_backoff_s) for k in range(self.attempts - 1))


@dataclass
class SessionReply:
    reply: ActReply                # the server's reply (action, adapter id and version, timings)
    retries: int                   # tries of this step beyond the first
    version: str                   # reply.adapter_version as text
    expected_version: str          # the version this adapter id was expected to answer with


class PolicySession:
    """One robot's episodes against tail-serve through `client`, one step at a time.

    - Retries: on silence, overload or a draining replica, each step is tried up to
      `retry.attempts` times with doubling waits; then ServerGone. While its adapter is still
      loading (adapter_loading), the wait is the reply's retry_after_ms instead.
    - Session replay: a server that came back (restarted, or the reply to a served step was
      lost) refuses the next step with bad_step; the session's window is then rebuilt on it
      by sending the kept frames again (as many as the server's context holds behind a step),
      so the next action sees the same context.
    - Fallback: while `adapter_id` is not served (unknown id, or its file rejected),
      `fallback_id` (e.g. "base") answers; `adapter_id` is asked again at every step, so the
      switch happens as soon as it is served. Without a fallback that is AdapterUnavailable.
    - Versions: each adapter id is expected to keep the version it first answered with (or
      `expected_version` for `adapter_id`); a step answered otherwise counts in
      `version_mismatches` (per episode) and each new version is logged once.
    Any other error reply is ServerRejected; ServerAbsent when no server answers at start.

        with PolicyClient("tail", client_settings(["tcp/192.168.1.10:7447"])) as client:
            session = PolicySession(client, "spatial", fallback_id="base")
            session.wait_for_server()
            session.start_episode("robot-0-episode-3", "put the bowl on the plate")
            for step in range(max_steps):
                answer = session.act(step, images, state)   # uint8 (2, H, W, 3), float32 (9,)
                robot.apply(answer.reply.action)
    """

    def __init__(self, client: PolicyClient, adapter_id: str, retry: RetryConfig | None = None,
                 fallback_id: str | None = None, expected_version: str | None = None,
                 log: logging.Logger | None = None):
        self.client = client
        self.adapter_id = adapter_id
        self.fallback_id = fallback_id
        self.retry = retry or RetryConfig()
        self.log = log or logging.getLogger("tail-client")
        self.expected_versions: dict[str, str] = {adapter_id: expected_version} if expected_version else {}
        self.version_mismatches = 0
        self._last_versions: dict[str, str] = {}
        self._on_fallback = False
        # the steps sent, as the server's window holds them: a rebuilt session replays the
        # ones behind the next step
        self._history = ContextWindow(DEFAULT_CONTEXT)
        self._session_id = ""
        self._instruction = ""

    def wait_for_server(self, timeout_s: float = 10.0) -> list[str]:
        """The live replicas, once at least one answers its health (ServerAbsent otherwise);
        the replay window takes the server's context from there."""
        try:
            replicas = self.client.wait_for_replicas(1, timeout_s)
            context = int(self.client.health().get("context", DEFAULT_CONTEXT))
        except PolicyError as e:
            raise ServerAbsent(e.message) from None
        self._history.resize(max(1, context))  # exactly the server's window
        return replicas

    def start_episode(self, session_id: str, instruction: str) -> None:
        self._session_id = session_id
        self._instruction = instruction
        self.version_mismatches = 0
        self._last_versions = {}
        self._history.clear()

    @property
    def expected_version(self) -> str | None:
        return self.expected_versions.get(self.adapter_id)

    def act(self, step: int, images: np.ndarray, state: np.ndarray) -> SessionReply:
        """The action for this step's observation (step 0 starts the episode's session)."""
        images = np.ascontiguousarray(images, dtype=np.uint8)
        state = np.asarray(state, dtype=np.float32)
        adapter_id = self.adapter_id
        try:
            reply, retries = self._send_with_retries(self._request(step, images, state, adapter_id))
            if self._on_fallback:
                self.log.warning("step %d: adapter %s is served now; leaving fallback %s", step, adapter_id,
                                 self.fallback_id)
                self._on_fallback = False
        except AdapterUnavailable as e:
            if not self.fallback_id:
                raise
            if not self._on_fallback:
                self.log.warning("step %d: %s; asking %s until it is served", step, e, self.fallback_id)
                self._on_fallback = True
            adapter_id = self.fallback_id
            reply, retries = self._send_with_retries(self._request(step, images, state, adapter_id))
        self._history.push((step, images, state))
        if reply.adapter_id != adapter_id:
            raise ServerRejected(f"asked adapter {adapter_id!r}, reply came from {reply.adapter_id!r}")
        version = str(reply.adapter_version)
        expected = self.expected_versions.setdefault(adapter_id, version)
        if version != expected:
            self.version_mismatches += 1
            if version != self._last_versions.get(adapter_id):  # log each new version once
                self.log.warning("step %d: adapter %s answered with version %s, expected %s", step,
                                 adapter_id, version, expected)
        self._last_versions[adapter_id] = version
        return SessionReply(reply, retries, version, expected)

    def _request(self, step: int, images: np.ndarray, state: np.ndarray, adapter_id: str,
                 reset: bool | None = None) -> ActRequest:
        return ActRequest(adapter_id=adapter_id, session_id=self._session_id, step=step,
                          images=images, state=state, instruction=self._instruction,
                          reset=step == 0 if reset is None else reset, client_time_ns=time.time_ns())

    def _send_with_retries(self, request: ActRequest) -> tuple[ActReply, int]:
        """(the reply, the tries it took beyond the first). Backoff on silence or overload; a
        bad_step refusal with frames kept rebuilds the session first (once per step: a second
        refusal is a real error)."""
        wait, last, rebuild, rebuilt = self.retry.backoff_s, "", False, False
        for attempt in range(self.retry.attempts):
            try:
                if rebuild:
                    self._replay_history(request.adapter_id)
                    rebuild, rebuilt = False, True
                return self.client.act(request), attempt
            except PolicyError as e:
                last = str(e)
                if e.code == "bad_step" and self._history.behind() and not rebuilt:
                    rebuild = True
                    continue
                if e.code in ("unknown_adapter", "adapter_invalid"):
                    raise AdapterUnavailable(f"tail-serve refused step {request.step}: {e}") from None
                if e.code not in RETRYABLE_CODES:
                    raise ServerRejected(f"tail-serve refused step {request.step}: {e}") from None
                if attempt + 1 < self.retry.attempts:
                    pause = wait if e.retry_after_s is None else min(e.retry_after_s, self.retry.max_backoff_s)
                    self.log.warning("step %d: %s; retry %d/%d in %.2f s", request.step, e, attempt + 1,
                                     self.retry.attempts - 1, pause)
                    time.sleep(pause)
                    if e.retry_after_s is None:
                        wait = min(wait * 2, self.retry.max_backoff_s)
        raise ServerGone(f"tail-serve stopped answering at step {request.step} after "
                         f"{self.retry.attempts} tries ({last})")

    def _replay_history(self, adapter_id: str) -> None:
        behind = self._history.behind()
        for i, (step, images, state) in enumerate(behind):
            self.client.act(self._request(step, images, state, adapter_id, reset=i == 0))
        self.log.warning("rebuilt session %s on the server from its last %d frames", self._session_id, len(behind))
