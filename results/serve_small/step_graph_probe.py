"""One session's steady steps in process, eager against its step graph (server/step_graph.py), per adapter kind.

A random small-preset base and one adapter file of each kind; one engine with step graphs off
and one with them on (1 torch thread, as tail-serve runs a small base) run the same episode
of STEPS steps, step by step in turn; the graph engine's build is waited for as soon as it
starts. Prints, per kind, the median ms per step over steps 50 on, and the largest
difference between the two engines' actions. One JSON line per kind.

    PYTHONPATH=. python results/serve_small/step_graph_probe.py [STEPS]
"""
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from policy.checkpoint import load_base
from server.engine import Engine, Work
from server.sessions import Frame
from server.store import AdapterStore, safetensors_loader
from server.testkit import make_adapter, make_base, observation

steps = int(sys.argv[1]) if len(sys.argv) > 1 else 300
torch.set_num_threads(1)
root = Path(tempfile.mkdtemp(prefix="step-graph-probe-"))
(root / "ad").mkdir()
base, fp = make_base(root / "base.safetensors")
kinds = ["lora", "prefix", "bottleneck", "roboadapter", "lora+prefix+bottleneck"]
for kind in kinds:
    make_adapter(root / "ad" / f"{kind.replace('+', '_')}.safetensors", base, fp, kind)
model, fp = load_base(root / "base.safetensors")
model = model.eval().requires_grad_(False)
store = AdapterStore(root / "ad", safetensors_loader(fp, torch.float32), fp)
store.initial_scan()
C = model.cfg.context


def episodes(engines: dict, entry, seed: int) -> tuple[dict, dict]:
    """The same episode on each engine, step by step in turn (so both see the same load on
    this shared machine); -> ms per step and actions, per engine."""
    rng = np.random.default_rng(seed)
    state = {name: ([], []) for name in engines}              # kept frames, kept tokens
    times = {name: [] for name in engines}
    actions = {name: [] for name in engines}
    for step in range(steps):
        frame = Frame(*observation(rng))
        for name, engine in engines.items():
            frames, tokens = state[name]
            start = time.perf_counter()
            result = engine.run([Work(entry, "s", step, "pick up the bowl", frame, frames, tokens)])[0]
            times[name].append((time.perf_counter() - start) * 1000)
            actions[name].append(result.action)
            state[name] = (result.frames[-(C - 1):], result.tokens[-(C - 1):])
            if engine.graphs is not None and step == C - 2 + engine.graphs.after:   # its build was just submitted
                engine.graphs.wait(30)
    return times, {name: np.array(a) for name, a in actions.items()}


for kind in kinds:
    entry = store.load(kind.replace("+", "_"))
    engines = {"eager": Engine(model, step_graphs=0), "graph": Engine(model)}
    times, actions = episodes(engines, entry, 0)
    print(json.dumps({"kind": kind, "steps": steps, "eager_ms": round(statistics.median(times["eager"][50:]), 3),
                      "graph_ms": round(statistics.median(times["graph"][50:]), 3),
                      "graph_steps": engines["graph"].graphs.graph_steps,
                      "max_abs_action_diff": float(np.abs(actions["eager"] - actions["graph"]).max())}))
