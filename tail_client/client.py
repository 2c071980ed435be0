"""PolicyClient: the small client `tail-sim` and `tail-bench serve` use to talk to `tail-serve`.

It watches the replicas' liveliness tokens (``<ns>/alive/<replica>``) and sends each request
to one live replica's own key (``<ns>/replica/<id>/act``), so replicas share the load instead
of all computing every request. A session id always maps to the same replica while that
replica lives (rendezvous hashing), because the server keeps per-session frame history.

    with PolicyClient("tail") as client:            # dials tcp/127.0.0.1:7447 by default
        client.wait_for_replicas()
        reply = client.act(ActRequest(adapter_id="spatial", session_id="ep0", step=0, ...))
        reply.action, reply.adapter_version

Imports torch nowhere; needs only numpy and eclipse-zenoh.
"""
from __future__ import annotations

import hashlib
import threading
import time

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

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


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
            raise PolicyError(msg.code, msg.message)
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

    def metrics(self, replica: str | None = None, timeout_s: float | None = None) -> dict:
        """Per-adapter requests, errors, p50/p99, loads, evictions ("adapters", "totals")."""
        return self._info("metrics", replica, timeout_s)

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
