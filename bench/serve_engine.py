"""The in-process ceiling of `speedup_vs_naive`: the two engines alone, without Zenoh.

`tail-bench serve` loads the base and adapter files it served into its own process and
times the batched engine on batches of 16 sessions over the 8 adapters against the naive
engine on the same requests one at a time (server/engine/engine.py's Engine, server/engine/naive.py's
NaiveEngine), with the servers' torch threads (one, for a small base). Every session is past its first `context`
steps, so each step encodes one new frame, as when served. What it leaves out is what a
served request adds on top (message coding, Zenoh, the session and reply bookkeeping, the
load generator on the same cores), none of which batching shares: the served ratio can
only come out lower than this one.
"""
from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

INSTRUCTION = "put the bowl on the plate"


def engine_ceiling(base: Path, folder: Path, adapters: list[str], dtype: str = "float32", batch: int = 16,
                   repeats: int = 25, threads: int = 0) -> dict:
    """-> {"engine_ms_per_request": {"batched_16": ms, "naive": ms}, "engine_speedup_vs_naive": x}."""
    import torch

    from policy.checkpoint import load_base
    from server.process.app import default_threads
    from server.engine.engine import Engine, Work
    from server.engine.naive import NaiveEngine
    from server.wire.sessions import Frame
    from server.store.store import AdapterStore, safetensors_loader
    from bench.testkit import observation

    previous_threads = torch.get_num_threads()
    try:
        dt = getattr(torch, dtype)
        model, fingerprint = load_base(base)
        torch.set_num_threads(threads or default_threads(model))
        model = model.to(dt).eval()
        model.requires_grad_(False)
        store = AdapterStore(folder, safetensors_loader(fingerprint, dt), fingerprint)
        store.initial_scan()
        entries = [store.resolve(a) for a in adapters]
        rng = np.random.default_rng(0)
        size, context = model.cfg.image_size, model.cfg.context

        def frame() -> Frame:
            return Frame(*observation(rng, size))

        per_request = {}
        for name, engine_cls in (("batched_16", Engine), ("naive", NaiveEngine)):
            engine = engine_cls(model, dt)
            windows = []   # each session's kept frames and tokens after one full-window step
            for i in range(batch):
                first = Work(entries[i % len(entries)], f"s{i}", context - 1, INSTRUCTION, frame(),
                             [frame() for _ in range(context - 1)], None)
                result = engine.run([first])[0]
                windows.append((result.frames[1:], result.tokens[1:]))
            times = []
            for _ in range(repeats):
                works = sorted((Work(entries[i % len(entries)], f"s{i}", context, INSTRUCTION, frame(), *windows[i])
                                for i in range(batch)), key=lambda w: w.entry.adapter_id)
                start = time.perf_counter()
                engine.run(works)          # the naive engine runs them one at a time
                times.append(time.perf_counter() - start)
            per_request[name] = statistics.median(times[3:]) * 1000 / batch
    finally:
        torch.set_num_threads(previous_threads)
    return {"engine_ms_per_request": {k: round(v, 3) for k, v in per_request.items()},
            "engine_speedup_vs_naive": round(per_request["naive"] / per_request["batched_16"], 2)}
