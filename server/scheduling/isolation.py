"""Failure containment for one batch: a request or an adapter that breaks the forward pass
fails only its own rows.

`run_isolated(engine, store, works)` runs the batch; if the forward pass raises, it re-runs
the rows per adapter version, then each row alone. Rows that still fail get an `internal`
error. When every row of one adapter version fails alone while the bare base computes the
same observation, the version is at fault, not the request: it is quarantined (the engine
forgets its cached forms, the store serves its previous weights again as a new version)
and its rows get `adapter_invalid`.
"""
from __future__ import annotations

import logging

from server.engine.engine import Engine, Result, Work
from server.store.store import BASE_ID, AdapterStore
from tail_client.protocol import ErrorReply

log = logging.getLogger("tail-serve")


def run_isolated(engine: Engine, store: AdapterStore, works: list[Work]) -> list[Result | ErrorReply]:
    """One Result or ErrorReply per work, in order."""
    try:
        return engine.run(works)
    except Exception as exc:
        log.warning("batch of %d failed (%s: %s); re-running its rows apart", len(works), type(exc).__name__, exc)
        first = exc
    groups: dict[tuple, list[int]] = {}
    for i, w in enumerate(works):
        groups.setdefault((w.entry.adapter_id, w.entry.version), []).append(i)
    out: list = [None] * len(works)
    for rows in groups.values():
        results = None
        if len(groups) > 1:
            try:
                results = engine.run([works[i] for i in rows])
            except Exception as exc:
                first = exc
        if results is None:
            results = [first] if len(works) == 1 else [_run_one(engine, works[i]) for i in rows]
            if all(isinstance(x, Exception) for x in results) and _adapter_at_fault(engine, store, works[rows[0]]):
                results = _quarantine(engine, store, works[rows[0]], results)
        for i, result in zip(rows, results):
            out[i] = ErrorReply("internal", f"forward pass failed: {type(result).__name__}: {result}") \
                if isinstance(result, Exception) else result
    return [ErrorReply(x.code, x.message, w.session_id, w.step) if isinstance(x, ErrorReply) else x
            for w, x in zip(works, out)]


def _run_one(engine: Engine, work: Work) -> Result | Exception:
    try:
        return engine.run([work])[0]
    except Exception as exc:
        return exc


def _adapter_at_fault(engine: Engine, store: AdapterStore, w: Work) -> bool:
    """The adapter, not the request: the same observation computes with the bare base."""
    if w.entry.adapter_id == BASE_ID:
        return False
    base = Work(store.resolve(BASE_ID), w.session_id, w.step, w.instruction, w.frame, w.kept_frames, None)
    return not isinstance(_run_one(engine, base), Exception)


def _quarantine(engine: Engine, store: AdapterStore, w: Work, results: list) -> list[ErrorReply]:
    reason = f"{type(results[0]).__name__}: {' '.join(str(results[0]).split())[:200]}"
    engine.forget(w.entry.adapter_id, w.entry.version)
    message = store.quarantine(w.entry.adapter_id, w.entry.version, f"failed at compute time ({reason})")
    return [ErrorReply("adapter_invalid", message) for _ in results]
