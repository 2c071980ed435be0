"""Per-episode state the server keeps so that a step encodes only its new frame.

A session (one robot episode) keeps its last `context` (8) encoded step tokens together
with the raw observations that produced them. Tokens are only valid for the
(adapter id, adapter version, instruction) that encoded them: when a request arrives for
the same session with another key (the adapter was hot-swapped mid-episode, say), the
kept raw frames are re-encoded with the new key, never mixed across versions.

Step rules: step 0 (or any step with reset=true) starts the session afresh; afterwards
each request must carry exactly the previous step + 1. Repeated, out-of-order or skipped
steps are refused with a message that says what was expected. Sessions idle for longer
than the TTL are dropped, and the table is bounded by count and by bytes (raw frames plus
tokens): past either bound the least recently used sessions, the idle ones, go first.
Also caches instruction embeddings per (adapter id, version, instruction), with an LRU
bound.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from tail_client.context import ContextWindow

TokenKey = tuple[str, int, str]  # (adapter id, version, instruction)


class StepError(ValueError):
    """A request whose step index does not continue its session; str(err) is one line."""


@dataclass
class Frame:
    images: np.ndarray          # uint8 (2, H, W, 3) exactly as received
    state: np.ndarray           # float32 (9,)


@dataclass
class Session:
    session_id: str
    key: TokenKey
    last_step: int
    frames: ContextWindow                           # Frame, oldest first
    tokens: ContextWindow                           # encoded tokens (n_embd,), same order as frames
    last_used: float = 0.0
    nbytes: int = 0                                 # frames + tokens held


def _own(token: Any) -> Any:
    """A token that holds only its own bytes (not a row view keeping a whole batch alive)."""
    if hasattr(token, "untyped_storage") and token.untyped_storage().nbytes() > token.numel() * token.element_size():
        return token.clone()
    return token


def _nbytes(frames, tokens) -> int:
    total = sum(f.images.nbytes + f.state.nbytes for f in frames)
    return total + sum(t.numel() * t.element_size() if hasattr(t, "numel") else 0 for t in tokens)


class SessionTable:
    def __init__(self, context: int = 8, ttl_s: float = 300.0, max_sessions: int = 10000,
                 max_bytes: int = 256 << 20):
        if context < 1:
            raise ValueError(f"context must be >= 1, got {context}")
        self.context = context
        self.ttl_s = ttl_s
        self.max_sessions = max_sessions
        self.max_bytes = max_bytes
        self._sessions: OrderedDict[str, Session] = OrderedDict()  # least recently used first
        # why recently dropped sessions went (id -> reason), so their next step says so;
        # bounded like the table (ids are at most 2,048 characters)
        self._gone: OrderedDict[str, str] = OrderedDict()
        self.nbytes = 0
        self.expired = 0         # dropped after ttl_s idle
        self.evicted = 0         # dropped for the count or byte bound

    def __len__(self) -> int:
        return len(self._sessions)

    def check(self, session_id: str, step: int, reset: bool) -> Session | None:
        """The session this step continues, None if it starts a new one; raises StepError.

        Does not change anything: a request whose compute fails leaves its session as it was.
        """
        if reset or step == 0:
            return None
        session = self._sessions.get(session_id)
        if session is None and session_id in self._gone:
            raise StepError(f"session {session_id!r} {self._gone[session_id]}, so step {step} has nothing to "
                            f"continue; send step 0 or reset=true")
        if session is None:
            raise StepError(f"session {session_id!r} is unknown at step {step} (never started, expired after "
                            f"{self.ttl_s:.0f} s idle, or served by another replica); send step 0 or reset=true")
        expected = session.last_step + 1
        if step == session.last_step:
            raise StepError(f"session {session_id!r}: step {step} repeated; expected step {expected}")
        if step < session.last_step:
            raise StepError(f"session {session_id!r}: step {step} is out of order (last was "
                            f"{session.last_step}); expected step {expected}")
        if step != expected:
            raise StepError(f"session {session_id!r}: step {step} skips steps; expected step {expected}")
        return session

    def history(self, session: Session | None, key: TokenKey) -> tuple[list[Frame], list[Any] | None]:
        """The kept window before this step: (frames, tokens), at most context-1 of each.

        tokens is None when the kept tokens were encoded with another key and the frames
        must be re-encoded with `key`.
        """
        if session is None or self.context == 1:
            return [], []
        frames = session.frames.behind()
        if session.key != key:
            return frames, None
        return frames, session.tokens.behind()

    def commit(self, session_id: str, step: int, key: TokenKey, tokens: list[Any], frames: list[Frame],
               now: float | None = None) -> None:
        """Record a served step: `tokens`/`frames` are the full window that was decoded (new one last)."""
        now = time.monotonic() if now is None else now
        frames, tokens = frames[-self.context:], [_own(t) for t in tokens[-self.context:]]
        session = Session(session_id, key, step, ContextWindow(self.context, frames),
                          ContextWindow(self.context, tokens), now, _nbytes(frames, tokens))
        self.drop(session_id)
        self._gone.pop(session_id, None)
        self._sessions[session_id] = session       # most recently used last
        self.nbytes += session.nbytes
        while len(self._sessions) > 1 and (len(self._sessions) > self.max_sessions or self.nbytes > self.max_bytes):
            bound = (f"the table holds {self.max_sessions} sessions" if len(self._sessions) > self.max_sessions
                     else f"all sessions' frames may take {self.max_bytes / 2**20:g} MiB")
            old_id, old = self._sessions.popitem(last=False)
            self.nbytes -= old.nbytes
            self.evicted += 1
            self._went(old_id, f"was evicted after step {old.last_step} (least recently used: {bound}, "
                               f"--max-sessions / --max-session-mb)")

    def _went(self, session_id: str, reason: str) -> None:
        self._gone[session_id] = reason
        while len(self._gone) > self.max_sessions:
            self._gone.popitem(last=False)

    def drop(self, session_id: str) -> None:
        old = self._sessions.pop(session_id, None)
        if old is not None:
            self.nbytes -= old.nbytes

    def expire(self, now: float | None = None) -> int:
        now = time.monotonic() if now is None else now
        stale = [sid for sid, s in self._sessions.items() if now - s.last_used > self.ttl_s]
        for sid in stale:
            self._went(sid, f"expired after {self.ttl_s:g} s idle (at step {self._sessions[sid].last_step})")
            self.drop(sid)
        self.expired += len(stale)
        return len(stale)


class TaskCache:
    """Instruction embeddings per (adapter id, version, instruction), least recently used
    evicted. Thread-safe: the adapter loader fills it ahead for an adapter's own tasks."""

    def __init__(self, capacity: int = 1024):
        self.capacity = capacity
        self._items: OrderedDict[TokenKey, Any] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: TokenKey) -> Any | None:
        with self._lock:
            value = self._items.get(key)
            if value is None:
                self.misses += 1
                return None
            self.hits += 1
            self._items.move_to_end(key)
            return value

    def put(self, key: TokenKey, value: Any) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def drop_version(self, adapter_id: str, version: int) -> None:
        with self._lock:
            for key in [k for k in self._items if k[:2] == (adapter_id, version)]:
                del self._items[key]

    def __len__(self) -> int:
        return len(self._items)
