"""tail-bench step-graph: one session's steady steps in process, eager against its step graph
(server/engine/step_graph.py), per adapter kind.

A random base of the preset and one adapter file of each kind; one engine with step graphs
off and one with them on run the same episode of --steps steps, step by step in turn (so both
see the same load on a shared machine); the graph engine's build is waited for as soon as it
starts. Per kind: the median ms per step after the first --skip steps, how many steps the
graph answered, and the largest difference between the two engines' actions.

    tail-bench step-graph                          # 300 steps, 1 thread, every kind, a table
    tail-bench step-graph --steps 60 --kinds lora --json
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from policy.checkpoint import load_base
from policy.config import PRESETS
from server.engine.engine import Engine, Work
from server.wire.sessions import Frame
from server.store.store import AdapterStore, safetensors_loader
from bench.testkit import make_adapter, make_base, observation
from toolbox import command_line

KINDS = ("lora", "prefix", "bottleneck", "roboadapter", "lora+prefix+bottleneck")
INSTRUCTION = "pick up the bowl"


def episode(engines: dict[str, Engine], entry, steps: int, context: int, seed: int = 0) -> tuple[dict, dict]:
    """The same episode on each engine, step by step in turn; -> ms per step and actions, per engine."""
    rng = np.random.default_rng(seed)
    kept = {name: ([], []) for name in engines}              # frames, tokens each session keeps
    times = {name: [] for name in engines}
    actions = {name: [] for name in engines}
    for step in range(steps):
        frame = Frame(*observation(rng))
        for name, engine in engines.items():
            frames, tokens = kept[name]
            start = time.perf_counter()
            result = engine.run([Work(entry, "s", step, INSTRUCTION, frame, frames, tokens)])[0]
            times[name].append((time.perf_counter() - start) * 1000)
            actions[name].append(result.action)
            kept[name] = (result.frames[-(context - 1):], result.tokens[-(context - 1):])
            if engine.graphs is not None and step == context - 2 + engine.graphs.after:  # its build was just submitted
                engine.graphs.wait(30)
    return times, {name: np.array(a) for name, a in actions.items()}


def run(args: argparse.Namespace, root: Path) -> list[dict]:
    (root / "ad").mkdir()
    base, fp = make_base(root / "base.safetensors", args.preset)
    for kind in args.kinds:
        make_adapter(root / "ad" / f"{kind.replace('+', '_')}.safetensors", base, fp, kind)
    model, fp = load_base(root / "base.safetensors")
    model = model.eval().requires_grad_(False)
    store = AdapterStore(root / "ad", safetensors_loader(fp, torch.float32), fp)
    store.initial_scan()
    rows = []
    for kind in args.kinds:
        entry = store.load(kind.replace("+", "_"))
        engines = {"eager": Engine(model, step_graphs=0), "graph": Engine(model)}
        times, actions = episode(engines, entry, args.steps, model.cfg.context)
        rows.append({"kind": kind, "steps": args.steps, "eager_ms": round(statistics.median(times["eager"][args.skip:]), 3),
                     "graph_ms": round(statistics.median(times["graph"][args.skip:]), 3),
                     "graph_steps": engines["graph"].graphs.graph_steps,
                     "max_abs_action_diff": float(np.abs(actions["eager"] - actions["graph"]).max())})
    return rows


def _kinds(text: str) -> list[str]:
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in KINDS]
    if unknown or not kinds:
        raise argparse.ArgumentTypeError(f"adapter kinds are {', '.join(KINDS)}; got {text!r}")
    return kinds


def build_parser() -> argparse.ArgumentParser:
    p = command_line.parser("tail-bench step-graph", __doc__)
    p.add_argument("--steps", type=int, default=300, help="steps of the one episode each engine runs")
    p.add_argument("--skip", type=int, default=50, help="first steps left out of the medians (the window filling, the build)")
    p.add_argument("--kinds", type=_kinds, default=list(KINDS), help="comma-separated adapter kinds (default: all)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="small", help="model preset of the random base")
    p.add_argument("--threads", type=int, default=1, help="torch threads (tail-serve runs a small base on 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0 <= args.skip < args.steps:
        print(f"tail-bench step-graph: --skip must be below --steps ({args.steps})", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="tail-step-graph-") as tmp:
        rows = run(args, Path(tmp))
    if args.json:
        command_line.print_json({"preset": args.preset, "threads": args.threads, "rows": rows})
        return 0
    print(f"{'kind':<24}{'eager ms':>10}{'graph ms':>10}{'by graph':>10}{'max |diff|':>12}")
    for r in rows:
        print(f"{r['kind']:<24}{r['eager_ms']:>10.3f}{r['graph_ms']:>10.3f}{r['graph_steps']:>10}{r['max_abs_action_diff']:>12.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
