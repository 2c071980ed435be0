"""Step graphs (server/engine/step_graph.py): a session alone on its adapter, past its first steps,
is served by a traced graph of the engine's step; the graph's actions are the plain
model's, it reads each version's tensors when called (a new version of a traced layout is
served by it at once, with its own weights), and traces are bounded.

In process, with the real store, batcher and engine of tests/test_engine_vs_model.py; the
reference is the plain model (sim_client.episode.LocalPolicy) on its own copy of the base.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from server.engine.step_graph import StepGraphs
from server.store.store import BASE_ID
from bench.testkit import observation
from tests import test_engine_vs_model
from tests.test_engine_vs_model import INSTRUCTION, KINDS, TOL, _diff, _name, _reference, _request, _server

files = test_engine_vs_model.files   # its base and adapter files, written once for this module too

STEPS = 30   # steady from step 7 (context 8); the graph is built after 16 steady steps, so ~7 steps by graph


def _episode(server, files, name: str, session: str, steps: int, rng, name_served: str | None = None) -> float:
    """One session's steps 0..steps-1 alone on adapter `name_served` (default: `name`, the
    spare file it was copied from), each built graph landed at once; -> the largest
    |server - plain model| over its actions."""
    served = name_served or name
    ref = _reference(files, None if name == BASE_ID else name)
    worst = 0.0
    for step in range(steps):
        obs = observation(rng)
        reply = server.act([_request(served, session, step, obs)])[0]
        assert (reply.adapter_id, reply.step) == (served, step)
        worst = max(worst, _diff(reply.action, ref.act(step, *obs).action))
        assert server.engine.graphs.wait(30)
    return worst


@pytest.mark.parametrize("name", [BASE_ID] + [_name(k) for k in KINDS])
def test_a_session_alone_is_served_by_its_graph_with_the_plain_models_actions(files, tmp_path, name):
    server = _server(files, tmp_path, [] if name == BASE_ID else [name])
    worst = _episode(server, files, name, "s", STEPS, np.random.default_rng(7))
    graphs = server.engine.graphs
    assert (graphs.builds, graphs.failed, len(graphs)) == (1, 0, 1)
    assert graphs.graph_steps == STEPS - 7 - graphs.after        # every steady step once its graph landed
    assert server.engine.graph_stats()["graph_steps"] == graphs.graph_steps
    assert graphs.traces == 1
    print(f"\n{name}: max |graph - model| = {worst:.2e} over {STEPS} steps, {graphs.graph_steps} by graph")
    assert worst <= TOL


def test_a_new_version_of_a_traced_layout_is_served_by_its_graph_at_once_with_its_own_weights(files, tmp_path):
    """The graph takes the adapter's tensors as inputs: a hot-swapped version of the same
    layout is served by the graph traced on the old one from its first steady step, and its
    actions are the new version's (a graph that held the old tensors would answer with those)."""
    from toolbox.files import atomic_copy

    atomic_copy(files["spare"] / "lora.safetensors", tmp_path / "a.safetensors")
    server = _server(files, tmp_path, [])
    rng = np.random.default_rng(8)
    _episode(server, files, "lora", "v1", STEPS, rng, name_served="a")
    graphs = server.engine.graphs
    assert (graphs.traces, graphs.graph_steps) == (1, STEPS - 7 - graphs.after)
    atomic_copy(files["spare"] / "lora_v2.safetensors", tmp_path / "a.safetensors")
    server.store.poll_once()
    assert server.store.resolve("a").version == 2
    before = graphs.graph_steps
    worst = _episode(server, files, "lora_v2", "v2", 20, rng, name_served="a")
    assert graphs.traces == 1 and graphs.graph_steps - before == 20 - 7   # every steady step, no new trace
    assert worst <= TOL, worst


def test_graphs_are_kept_per_layout_least_recently_used_first_and_traces_are_bounded(files, tmp_path):
    server = _server(files, tmp_path, ["lora", "prefix"])
    graphs = server.engine.graphs
    graphs.capacity, graphs.max_traces = 1, 2
    rng = np.random.default_rng(9)
    _episode(server, files, "lora", "a", 24, rng)
    _episode(server, files, "prefix", "b", 24, rng)
    assert (graphs.traces, graphs.builds, len(graphs)) == (2, 2, 1)   # capacity 1: lora's graph went
    worst = _episode(server, files, "lora", "c", 24, rng)              # no third trace: eager, still right
    assert (graphs.traces, len(graphs)) == (2, 1) and "2 traces made" in graphs.off
    assert server.engine.graph_stats()["graphs_off"] == graphs.off and worst <= TOL


def test_a_graph_traced_while_other_batches_run_records_only_its_own_step(files, tmp_path):
    """The trace runs on the build thread while the serving thread goes on with other batches
    (the tracer's state is per thread): the graph's actions are still the plain model's."""
    server = _server(files, tmp_path, ["lora", "prefix"])
    rng = np.random.default_rng(12)
    ref, other = _reference(files, "lora"), _reference(files, "prefix")
    worst, other_step = 0.0, 0
    for step in range(STEPS):
        obs = observation(rng)
        reply = server.act([_request("lora", "a", step, obs)])[0]
        worst = max(worst, _diff(reply.action, ref.act(step, *obs).action))
        building = server.engine.graphs._building
        while building is not None and not building[1].done() and other_step < 200:   # the build in flight
            obs = observation(rng)
            reply = server.act([_request("prefix", "b", other_step, obs)])[0]
            worst = max(worst, _diff(reply.action, other.act(other_step, *obs).action))
            other_step += 1
    graphs = server.engine.graphs
    assert other_step > 0 and graphs.builds == 1 and len(graphs) == 1
    assert graphs.graph_steps == STEPS - 7 - graphs.after       # every lora step once it landed
    assert worst <= TOL, worst


def test_bfloat16_serving_of_the_small_preset_and_its_step_graph(files, tmp_path):
    """`tail-serve --dtype bfloat16` on the small preset (its keypoint grid read in float32:
    a bf16 grid against float32 softmax weights raised): the graph's actions are the bf16
    eager step's, and both are the float32 plain model's to bf16 precision."""
    from policy.checkpoint import load_base
    from toolbox.files import atomic_copy
    from server.engine.engine import Engine, Work
    from server.wire.sessions import Frame
    from server.store.store import AdapterStore, safetensors_loader

    atomic_copy(files["spare"] / "lora.safetensors", tmp_path / "lora.safetensors")
    model, fp = load_base(files["root"] / "base.safetensors")
    model = model.to(torch.bfloat16).eval().requires_grad_(False)
    store = AdapterStore(tmp_path, safetensors_loader(fp, torch.bfloat16), fp)
    store.initial_scan()
    entry = store.load("lora")
    engines = {"graph": Engine(model, torch.bfloat16), "eager": Engine(model, torch.bfloat16, step_graphs=0)}
    kept = {name: ([], []) for name in engines}
    ref, rng, to_model, to_eager = _reference(files, "lora"), np.random.default_rng(13), 0.0, 0.0
    for step in range(STEPS):
        frame = Frame(*observation(rng))
        out = {}
        for name, engine in engines.items():
            out[name] = engine.run([Work(entry, "s", step, INSTRUCTION, frame, *kept[name])])[0]
            kept[name] = (out[name].frames[-7:], out[name].tokens[-7:])
        to_eager = max(to_eager, _diff(out["graph"].action, out["eager"].action))
        to_model = max(to_model, _diff(out["graph"].action, ref.act(step, frame.images, frame.state).action))
        assert engines["graph"].graphs.wait(30)
    assert engines["graph"].graphs.graph_steps == STEPS - 7 - engines["graph"].graphs.after
    print(f"\nbf16: graph vs eager {to_eager:.1e}, vs the float32 model {to_model:.1e}")
    assert to_eager <= 1e-6 and to_model <= 0.03


def _inputs():
    return (torch.zeros(1, 2, 8, 8, 3, dtype=torch.uint8), torch.zeros(1, 9), torch.ones(1, 4), torch.ones(1, 7, 4), ())


def test_a_graph_that_differs_from_the_eager_step_is_not_used():
    """A step whose trace fixes a value that changes afterwards (here a Python float): the
    check against the eager step catches it; the version stays eager and is not traced again."""
    scale = [1.0]

    def step(images, state, task, kept, adapter):
        out = kept.sum(dim=1) * scale[0]
        scale[0] += 1.0
        return out, task

    graphs = StepGraphs(step, after=2)
    worker = graphs_worker()
    for _ in range(4):
        assert graphs.get(()) is None
        graphs.note((), None, _inputs, worker)
        assert graphs.wait(10)
    assert (graphs.builds, graphs.failed, len(graphs)) == (0, 1, 0)


def test_a_trace_that_raises_turns_graphs_off():
    def step(images, state, task, kept, adapter):
        if torch._C._get_tracing_state() is not None:
            raise RuntimeError("an operator the tracer cannot record")
        return kept.sum(dim=1), task

    graphs, worker = StepGraphs(step, after=1), graphs_worker()
    graphs.note((), None, _inputs, worker)
    assert graphs.wait(10) and graphs.get(()) is None
    assert graphs.failed == 1 and "cannot record" in graphs.off
    graphs._steps.clear()
    graphs.note((), None, _inputs, worker)                        # not traced again
    assert graphs._building is None and (graphs.builds, graphs.traces) == (0, 1)


def test_graphs_of_the_patch_stem_with_the_int8_patch_embedding(tmp_path, monkeypatch):
    """The paper's patch stem, with the exact int8 patch embedding (server/engine/patch_embedding.py)
    forced on (the engine picks it where int8 matmuls are faster): the traced step holds it."""
    from policy.checkpoint import load_base
    from server.engine.engine import Engine, Work
    from server.engine.patch_embedding import PatchEmbedding
    from server.wire.sessions import Frame
    from server.store.store import AdapterStore, safetensors_loader
    from bench.testkit import make_adapter, make_base
    from sim_client.episode import LocalPolicy

    monkeypatch.setattr(PatchEmbedding, "_int8_is_faster", lambda self: True)
    (tmp_path / "ad").mkdir()
    base = tmp_path / "base.safetensors"
    model, fp = make_base(base, overrides={"vision_stem": "patch", "patch_size": 16, "vision_pool": "cls",
                                           "state_fk": False}, seed=5)
    make_adapter(tmp_path / "ad" / "a.safetensors", model, fp, "lora+prefix+bottleneck", seed=6)
    model, _ = load_base(base)
    store = AdapterStore(tmp_path / "ad", safetensors_loader(fp, torch.float32), fp)
    store.initial_scan()
    entry = store.load("a")
    engine = Engine(model.eval().requires_grad_(False))
    assert engine.graphs is not None
    ref = LocalPolicy.from_files(str(base), str(tmp_path / "ad" / "a.safetensors"))
    ref.start_episode("ref", "pick up the bowl")
    rng, frames, tokens, worst = np.random.default_rng(10), [], [], 0.0
    for step in range(STEPS):
        frame = Frame(*observation(rng))
        result = engine.run([Work(entry, "s", step, "pick up the bowl", frame, frames, tokens)])[0]
        worst = max(worst, _diff(result.action, ref.act(step, frame.images, frame.state).action))
        frames, tokens = result.frames[-7:], result.tokens[-7:]
        assert engine.graphs.wait(30)
    assert engine.graphs.graph_steps == STEPS - 7 - engine.graphs.after and engine.graphs.failed == 0
    assert worst <= TOL, worst


def graphs_worker():
    from server.engine.pool_build import build_worker

    pool = build_worker()
    return lambda: pool
