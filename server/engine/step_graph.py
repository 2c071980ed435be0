"""Traced graphs of the steady step: one session, a full window, one adapter layout.

A small-preset step is ~1.5 ms of arithmetic inside ~500 operator calls, and most of its
time is Python between them. A TorchScript trace of the same calls replays them from C++,
without that Python (the figures: results/serve_small/COMMANDS.md). A trace
is specific, as the CUDA graphs that LLM servers capture per batch size are: it holds the
branches taken when it was traced. So a graph serves only the case it was traced for, a
batch of one row past its first `context` steps, and every other batch runs eagerly. That
case is what a robot alone on its adapter sends at every control step.

The adapter's tensors are the graph's inputs, not part of it: a graph fits every adapter
version of one layout (`layout_of`: its tensors' names, shapes and dtypes, and the sites
whose q/k/v weight has its LoRA merged in), and each call reads the version's tensors as
they are then, so nothing it holds can go stale (a pool slot written over, a hot swap).
A version of a layout already traced is served by its graph from its first steady step.

A layout's graph is built once versions of it have served `after` steady steps, on the
engine's build thread (server.engine.pool_build.build_worker), so no batch waits for it. It is
checked against the eager step on the inputs it was traced with (else not used, logged);
a trace that raises (an operator the tracer cannot record) turns graphs off, logged.
TorchScript keeps every traced function for the life of the process (~10 MB each for the
small preset's step, measured), so at most `max_traces` are made; at most `capacity`
graphs are kept, the least recently used dropped first.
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


def layout_of(weights) -> tuple:
    """What a graph traced on this adapter (None: the base; else an AdapterWeights, merged
    view or not) fixes: its tensors' names, shapes and dtypes, the block sites of the step
    whose merged q/k/v weight it holds, and those it found nothing to merge at. (The text
    tower's sites are left out: the step takes task embeddings, and whether an instruction
    was embedded with the merged form or before it must not make another layout.)"""
    if weights is None:
        return ()
    merged = {site: hit for site, hit in (weights._merged or {}).items() if not site.startswith("text.")}
    return (tuple((name, tuple(t.shape), t.dtype) for name, t in sorted(weights.tensors.items())),
            tuple(sorted(site for site, hit in merged.items() if hit[1] is not None)),
            tuple(sorted(site for site, hit in merged.items() if hit[1] is None)))


def adapter_inputs(weights, layout: tuple) -> tuple:
    """The graph inputs that carry this adapter: its tensors, then its merged q/k/v weights, in
    the layout's order (KeyError: a merged weight the layout has is not made yet)."""
    if not layout:
        return ()
    names, merged_sites, _ = layout
    return (tuple(weights.tensors[name] for name, _, _ in names)
            + tuple(weights._merged[site][1].weight for site in merged_sites))


def merged_hits(weights, layout: tuple) -> dict:
    """The layout's sites' entries of this adapter's merged form, (key, merged linear or None)
    each: what a trace rebuilds its adapter with (their bias and key are the base's)."""
    return {site: weights._merged[site] for site in layout[1] + layout[2]} if layout else {}


def _rebuilt(layout: tuple, inputs: tuple, hits: dict):
    """Inside a trace: an adapter whose tensors are the graph's inputs, merged like `hits`."""
    if not layout:
        return None
    from adapters.weights import AdapterWeights
    from policy.blocks import FrozenLinear

    names, merged_sites, plain_sites = layout
    adapter = AdapterWeights(dict(zip((name for name, _, _ in names), inputs))).merged_view()
    for site, weight in zip(merged_sites, inputs[len(names):]):
        key, linear = hits[site]
        adapter._merged[site] = (key, FrozenLinear.stored(weight, linear.bias, linear.transposed))
    for site in plain_sites:
        adapter._merged[site] = hits[site]                  # (key, None): no LoRA at that site
    return adapter


def trace_step(step: StepFn, layout: tuple, hits: dict, inputs: tuple, tolerance: float = 1e-4):
    """A traced graph of `step` for adapters of `layout`; inputs: (images, state, task, kept,
    adapter tensors). Checked against the eager step on them; -> (graph, max abs difference
    of its outputs), graph None if they differ."""
    def fixed(images, state, task, kept, tensors):
        return step(images, state, task, kept, _rebuilt(layout, tensors, hits))

    with torch.inference_mode():
        want = fixed(*inputs)
    with torch.no_grad():
        graph = torch.jit.trace(fixed, inputs, check_trace=False)
    with torch.inference_mode():
        for _ in range(2):    # the executor profiles its first runs, then optimises
            graph(*inputs)
        got = graph(*inputs)
    diff = max(float((w.float() - g.float()).abs().max()) for w, g in zip(want, got))
    return (graph if diff <= tolerance else None), diff


class StepGraphs:
    def __init__(self, step: StepFn, capacity: int = 4, after: int = 16, max_traces: int = 8):
        """step: the engine's steady step (see StepFn); capacity: graphs kept; after: steady
        steps a layout serves eagerly before its graph is built; max_traces: traces made in all."""
        self.step, self.capacity, self.after, self.max_traces = step, capacity, after, max_traces
        self._graphs: OrderedDict[tuple, object] = OrderedDict()   # layout -> graph, LRU
        self._steps: OrderedDict[tuple, int] = OrderedDict()       # eager steady steps per layout
        self._building: tuple | None = None                        # (layout, Future) in flight
        self.traces = 0
        self.builds = 0
        self.failed = 0
        self.graph_steps = 0
        self.off: str | None = None   # why no graph is built any more

    def __len__(self) -> int:
        return len(self._graphs)

    def get(self, layout: tuple):
        """The graph of adapters of `layout`, or None (a finished build lands here first)."""
        self._land()
        graph = self._graphs.get(layout)
        if graph is not None:
            self._graphs.move_to_end(layout)
            self.graph_steps += 1
        return graph

    def note(self, layout: tuple, template, inputs: Callable[[], tuple],
             worker: Callable[[], ThreadPoolExecutor]) -> None:
        """An adapter of `layout` (`template`) served one steady step eagerly; the layout's
        `after`-th starts its build on worker(), if no other build is in flight, on inputs()
        (the step's graph inputs, made only then: the eager step makes its own)."""
        n = self._steps.pop(layout, 0) + 1
        self._steps[layout] = n
        while len(self._steps) > 4 * self.capacity:
            self._steps.popitem(last=False)
        if n < self.after or self._building is not None or self.off is not None:
            return
        if self.traces >= self.max_traces:
            self.off = f"{self.max_traces} traces made (each is kept for the life of the process)"
            log.info("step graphs: %s; further layouts run eagerly", self.off)
            return
        self.traces += 1
        # copies: the adapter's tensors may be views of a pool slot written over while it traces
        example = inputs()
        example = tuple(t.clone() for t in example[:4]) + (tuple(t.clone() for t in example[4]),)
        self._building = (layout, worker().submit(self._build, layout, merged_hits(template, layout), example))

    def _build(self, layout: tuple, hits: dict, inputs: tuple):
        start = time.perf_counter()
        graph, diff = trace_step(self.step, layout, hits, inputs)
        return graph, diff, time.perf_counter() - start

    def _land(self) -> None:
        building = self._building
        if building is None or not building[1].done():
            return
        self._building = None
        layout, future = building
        self._steps.pop(layout, None)
        name = describe(layout)
        try:
            graph, diff, seconds = future.result()
        except Exception as exc:   # e.g. an operator the tracer cannot record: it would fail for every layout
            self.failed += 1
            self.off = f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
            log.warning("step graph for %s could not be traced (%s); no more step graphs, every step eager", name, self.off)
            return
        if graph is None:
            self.failed += 1
            self._steps[layout] = -(10 ** 9)             # not traced again
            log.warning("step graph for %s: its outputs differ from the eager step's by %.2e; kept eager", name, diff)
            return
        self.builds += 1
        self._graphs[layout] = graph
        while len(self._graphs) > self.capacity:
            self._graphs.popitem(last=False)
        log.info("step graph for %s built in %.0f ms", name, seconds * 1000)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for a build in flight and land it (tests, benchmarks); True if none is left."""
        if self._building is not None:
            futures.wait([self._building[1]], timeout_s)
            self._land()
        return self._building is None


def describe(layout: tuple) -> str:
    """A layout in a log line."""
    if not layout:
        return "the base"
    names, merged_sites, _ = layout
    return f"adapters of {len(names)} tensors and {len(merged_sites)} merged q/k/v weights"
