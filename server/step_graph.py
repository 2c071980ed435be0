"""Traced graphs of the steady step: one session, a full window, one adapter version.

A small-preset step is ~1.5 ms of arithmetic inside ~500 operator calls, and most of its
time is Python between them. A TorchScript trace of the same calls replays them from C++:
a LoRA step went from 5.3-6.5 to 3.4-4.2 ms here (results/serve_small/COMMANDS.md). A trace is
specific, as the CUDA graphs that LLM servers capture per batch size are: it holds the
branches taken and the tensors read when it was traced. So a graph serves only the case
it was traced for, a batch of one row past its first `context` steps on one adapter
version, and every other batch runs eagerly. That case is what a robot alone on its
adapter sends at every control step.

A version's graph is built once it has served `after` such steps, on the engine's build
thread (server.pool_build.build_worker), so no batch waits for it:
- from a private copy of the version's tensors: a trace holds the tensors it read by
  reference, and the pool slot a version's weights are views of is written over when the
  slot is reused. The base's tensors are shared; tail-serve never changes them;
- checked against the eager step on the inputs it was traced with (else dropped, logged);
  a trace that raises (an operator the tracer cannot record) turns graphs off, logged.
At most `capacity` graphs are kept, the least recently used dropped first; a version taken
out of service or unloaded drops its graph.
"""
from __future__ import annotations

import logging
import time
import warnings
from collections import OrderedDict
from concurrent import futures
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import torch

log = logging.getLogger("tail-serve")
# a trace warns for every Python value it fixes; fixing them is the point (see above)
warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)

StepFn = Callable[..., tuple]   # (images, state, task, kept, adapter) -> (actions, new tokens)


def private_copy(weights):
    """The adapter's weights with tensors of their own (None stays None): what a graph may hold."""
    if weights is None:
        return None
    from adapters.weights import AdapterWeights

    own = AdapterWeights({k: t.clone() for k, t in weights.tensors.items()})
    return own.merged_view()   # LoRA merged into q/k/v: one projection per site, as the eager merged form


def held_bytes(adapter) -> int:
    """What a graph's private adapter copy holds: its tensors and the merged q/k/v weights made from them."""
    if adapter is None:
        return 0
    merged = [hit[1].weight for hit in (adapter._merged or {}).values() if hit[1] is not None]
    return adapter.nbytes + sum(w.numel() * w.element_size() for w in merged)


def trace_step(step: StepFn, adapter, inputs: tuple, tolerance: float = 1e-4):
    """A traced graph of `step` with `adapter` fixed, checked against the eager step on
    `inputs`; -> (graph, max abs difference of the actions), graph None if they differ."""
    def fixed(images, state, task, kept):
        return step(images, state, task, kept, adapter)

    with torch.inference_mode():
        want = step(*inputs, adapter)   # and what the adapter makes on first use (merged q/k/v) is made
    with torch.no_grad():               # here, so the graph reads it rather than making it every step
        graph = torch.jit.trace(fixed, inputs, check_trace=False)
    with torch.inference_mode():
        for _ in range(2):    # the executor profiles its first runs, then optimises
            graph(*inputs)
        got = graph(*inputs)
    diff = max(float((w.float() - g.float()).abs().max()) for w, g in zip(want, got))
    return (graph if diff <= tolerance else None), diff


class StepGraphs:
    def __init__(self, step: StepFn, capacity: int = 8, after: int = 16):
        """step: the engine's steady step (see StepFn); capacity: graphs kept; after: steady
        steps a version serves eagerly before its graph is built."""
        self.step, self.capacity, self.after = step, capacity, after
        self._graphs: OrderedDict[tuple, tuple] = OrderedDict()   # (id, version) -> (graph, bytes held), LRU
        self._steps: OrderedDict[tuple, int] = OrderedDict()       # eager steady steps per version
        self._building: tuple | None = None                        # (key, Future, still wanted) in flight
        self.builds = 0
        self.failed = 0
        self.graph_steps = 0
        self.off: str | None = None   # why no graph is built any more (a trace that raised)

    def __len__(self) -> int:
        return len(self._graphs)

    def get(self, key: tuple):
        """The graph of version `key`, or None (a finished build lands here first)."""
        self._land()
        held = self._graphs.get(key)
        if held is None:
            return None
        self._graphs.move_to_end(key)
        self.graph_steps += 1
        return held[0]

    def nbytes(self) -> int:
        """The adapter tensors the kept graphs hold (their copies; the base's tensors are shared)."""
        return sum(n for _, n in list(self._graphs.values()))

    def note(self, key: tuple, weights, inputs: tuple, worker: Callable[[], ThreadPoolExecutor]) -> None:
        """Version `key` served one steady step eagerly on `inputs`; its `after`-th starts its
        build on worker() if no other build is in flight."""
        n = self._steps.pop(key, 0) + 1
        self._steps[key] = n
        while len(self._steps) > 4 * self.capacity:
            self._steps.popitem(last=False)
        if n < self.after or self._building is not None or self.off is not None:
            return
        adapter = private_copy(weights)                  # on this thread: the slot may be reused next batch
        example = tuple(t.clone() for t in inputs)
        self._building = (key, worker().submit(self._build, adapter, example), True)

    def _build(self, adapter, inputs: tuple):
        start = time.perf_counter()
        graph, diff = trace_step(self.step, adapter, inputs)
        return graph, diff, time.perf_counter() - start, held_bytes(adapter)

    def _land(self) -> None:
        building = self._building
        if building is None or not building[1].done():
            return
        self._building = None
        key, future, live = building
        if not live:
            return                                       # its version left service while it was built
        self._steps.pop(key, None)
        try:
            graph, diff, seconds, nbytes = future.result()
        except Exception as exc:   # e.g. an operator the tracer cannot record: it would fail for every version
            self.failed += 1
            self.off = f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
            log.warning("step graph for %s v%d could not be traced (%s); no more step graphs, every step eager",
                        *key, self.off)
            return
        if graph is None:
            self.failed += 1
            self._steps[key] = -(10 ** 9)                # not tried again for this version
            log.warning("step graph for %s v%d: actions differ from the eager step's by %.2e; kept eager", *key, diff)
            return
        self.builds += 1
        self._graphs[key] = (graph, nbytes)
        while len(self._graphs) > self.capacity:
            self._graphs.popitem(last=False)
        log.info("step graph for %s v%d built in %.0f ms", *key, seconds * 1000)

    def drop(self, key: tuple) -> None:
        """Version `key` left service: its graph, its count and any build of it in flight go."""
        self._graphs.pop(key, None)
        self._steps.pop(key, None)
        if self._building is not None and self._building[0] == key:
            self._building = (key, self._building[1], False)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for a build in flight and land it (tests, benchmarks); True if none is left."""
        if self._building is not None:
            futures.wait([self._building[1]], timeout_s)
            self._land()
        return self._building is None
