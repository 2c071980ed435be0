"""The server's inference path against the plain model, in-process (no Zenoh).

The server side is what `tail-serve` runs for a batch of act requests: the real adapter
store (real files, the real loader), session table, batcher validation/grouping and the
engine, whose model is in inference form (fused q/k/v, quick-GELU folded, uint8 patches
times the folded patch matrix, merged-LoRA single-adapter batches, the AdapterPool for
mixed batches). Only the Zenoh query is replaced by an object that keeps the reply bytes.

The reference is `sim_client.episode.LocalPolicy` on a separately loaded copy of the same
base file whose blocks were never prepared for inference: the plain model code path
(float images /255, CLIP normalisation, three q/k/v projections, per-site LoRA), with the
same rolling window of `context` step tokens.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from adapters import AdapterWeights
from adapters.file import load_adapter
from policy.blocks import Block
from policy.checkpoint import load_base
from toolbox.files import atomic_copy
from server.scheduling.batcher import Batcher
from server.engine.engine import Engine
from server.wire.sessions import SessionTable
from server.store.store import BASE_ID, AdapterStore, safetensors_loader
from bench.testkit import make_adapter, make_base, observation
from sim_client.episode import LocalPolicy
from tail_client.protocol import ActReply, ActRequest, ErrorReply, decode, encode
from tests.server_fixtures import FakeQuery

TOL = 1e-5        # float32: server path vs plain model
EFFECT = 1e-3     # an adapter (or a new version) must move the action at least this much
INSTRUCTION = "put the bowl on the plate"
# Adapter tensors ~ N(init, SCALE^2). Much larger ones (0.2) make this random network so
# sensitive that the plain model's own float32 result is ~1e-5 from its float64 one.
SCALE = 0.05
KINDS = ["lora", "prefix", "bottleneck", "roboadapter", "lora+prefix+bottleneck"]


def _name(method: str) -> str:
    return method.replace("+", "_")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("engine_vs_model")
    model, fp = make_base(root / "base.safetensors", seed=3)
    spare = root / "spare"
    spare.mkdir()
    for i, method in enumerate(KINDS):
        # random, non-zero tensors: every adapter clearly changes the actions (checked below)
        make_adapter(spare / f"{_name(method)}.safetensors", model, fp, method, seed=10 + i, scale=SCALE)
    make_adapter(spare / "lora_v2.safetensors", model, fp, "lora", seed=99, scale=SCALE)
    ref_model, _ = load_base(root / "base.safetensors")   # never handed to an Engine
    ref_model.eval().requires_grad_(False)
    return {"root": root, "fp": fp, "spare": spare, "ref_model": ref_model}


class InProcessServer:
    """What `tail-serve` builds in server/process/app.py load(), minus Zenoh; float32."""

    def __init__(self, base: Path, folder: Path, fp: str):
        model, fingerprint = load_base(base)
        assert fingerprint == fp
        model = model.to(torch.float32).eval()
        model.requires_grad_(False)
        self.store = AdapterStore(folder, safetensors_loader(fingerprint, torch.float32), fingerprint)
        self.store.initial_scan()
        self.sessions = SessionTable(context=model.cfg.context)
        self.engine = Engine(model, torch.float32)
        self.batcher = Batcher(self.engine, self.store, self.sessions, "in-process")

    def act(self, requests: list[ActRequest]) -> list[ActReply]:
        """One batch, exactly as the batcher loop processes it."""
        queries = [FakeQuery(encode(r)) for r in requests]
        for q in queries:
            self.batcher.submit(q)
        self.batcher._process([self.batcher.queue.popleft() for _ in queries])
        replies = [decode(q.data, (ActReply, ErrorReply)) for q in queries]
        errors = [r for r in replies if isinstance(r, ErrorReply)]
        assert not errors, errors
        return replies


def _server(files, folder: Path, names: list[str]) -> InProcessServer:
    for name in names:
        atomic_copy(files["spare"] / f"{name}.safetensors", folder / f"{name}.safetensors")
    return InProcessServer(files["root"] / "base.safetensors", folder, files["fp"])


def _reference(files, name: str | None) -> LocalPolicy:
    """The plain in-process policy for adapter file `name` (None: the bare base)."""
    model = files["ref_model"]
    assert all(b._mlp is None and b.self_attn._qkv is None for b in model.modules() if isinstance(b, Block))
    if name is None:
        policy = LocalPolicy(model, None)
    else:
        tensors, _ = load_adapter(files["spare"] / f"{name}.safetensors", base_fingerprint=files["fp"])
        policy = LocalPolicy(model, AdapterWeights.from_tensors(tensors), adapter_id=name)
    policy.start_episode("ref", INSTRUCTION)
    return policy


def _request(adapter_id: str, session: str, step: int, obs) -> ActRequest:
    images, state = obs
    return ActRequest(adapter_id, session, step, images, state, INSTRUCTION)


def _diff(a, b) -> float:
    return float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max())


def _batch_matches_plain(server, files, rng, adapters: list[str], tag: str) -> None:
    """One batch, a new session per row on `adapters`; every reply is its adapter's and equals
    the plain model's action."""
    obs = [observation(rng) for _ in adapters]
    replies = server.act([_request(a, f"{tag}_{i}", 0, o) for i, (a, o) in enumerate(zip(adapters, obs))])
    for a, o, reply in zip(adapters, obs, replies):
        assert reply.adapter_id == a
        assert _diff(reply.action, _reference(files, None if a == BASE_ID else a).act(0, *o).action) <= TOL, a


def test_base_matches_plain_model(files, tmp_path):
    server = _server(files, tmp_path, [])
    rng = np.random.default_rng(0)
    obs = [observation(rng) for _ in range(3)]
    one = server.act([_request(BASE_ID, "b0", 0, obs[0])])[0]
    three = server.act([_request(BASE_ID, f"b{i + 1}", 0, o) for i, o in enumerate(obs)])
    worst = 0.0
    for o, reply in zip([obs[0]] + obs, [one] + three):
        assert (reply.adapter_id, reply.adapter_version) == (BASE_ID, 1)
        worst = max(worst, _diff(reply.action, _reference(files, None).act(0, *o).action))
    print(f"\nbase: max |server - model| = {worst:.2e}")
    assert worst <= TOL


def test_single_lora_merged_path_matches_plain_model(files, tmp_path):
    server = _server(files, tmp_path, ["lora"])
    rng = np.random.default_rng(1)
    obs = [observation(rng) for _ in range(3)]
    replies = server.act([_request("lora", f"l{i}", 0, o) for i, o in enumerate(obs)])
    assert len(server.engine.forms.merged) == 1 and server.engine.forms.pool is None   # the merged-LoRA path ran
    worst, effect = 0.0, np.inf
    for o, reply in zip(obs, replies):
        assert (reply.adapter_id, reply.adapter_version) == ("lora", 1)
        expected = _reference(files, "lora").act(0, *o).action
        worst = max(worst, _diff(reply.action, expected))
        effect = min(effect, _diff(expected, _reference(files, None).act(0, *o).action))
    print(f"\nlora (merged): max |server - model| = {worst:.2e}; min |lora - base| = {effect:.2e}")
    assert effect >= EFFECT                    # the adapter really changes what is compared
    assert worst <= TOL


def test_mixed_batch_pool_path_matches_plain_model(files, tmp_path):
    names = [_name(m) for m in KINDS]
    server = _server(files, tmp_path, names)
    rng = np.random.default_rng(2)
    # unsorted, with repeats, base in the middle: the batcher groups the rows by adapter
    ids = [names[4], BASE_ID, names[0], names[2], names[1], names[3], names[0], BASE_ID, names[4]]
    obs = [observation(rng) for _ in ids]
    replies = server.act([_request(a, f"m{i}", 0, o) for i, (a, o) in enumerate(zip(ids, obs))])
    assert server.engine.forms.pool_builds == 1 and not server.engine.forms.merged     # the AdapterPool path ran
    worst, per_kind = 0.0, {}
    for a, o, reply in zip(ids, obs, replies):
        assert reply.adapter_id == a and reply.batch_size == len(ids)
        expected = _reference(files, None if a == BASE_ID else a).act(0, *o).action
        worst = max(worst, _diff(reply.action, expected))
        if a != BASE_ID:
            per_kind[a] = min(per_kind.get(a, np.inf), _diff(expected, _reference(files, None).act(0, *o).action))
    print(f"\nmixed: max |server - model| = {worst:.2e}; min |adapter - base| per kind = "
          + ", ".join(f"{k} {v:.2e}" for k, v in per_kind.items()))
    assert min(per_kind.values()) >= EFFECT
    assert worst <= TOL


@pytest.mark.parametrize("mixed", [False, True], ids=["one-adapter", "mixed"])
def test_consecutive_steps_rolling_window_match_local_policy(files, tmp_path, mixed):
    """Steps 0..11 of each session: the window fills (8 tokens) and then rolls; the server
    reuses each session's kept tokens. Mixed: sessions of different adapters start in
    different batches, so one batch holds windows of different lengths."""
    names = [_name(m) for m in KINDS]
    server = _server(files, tmp_path, names)
    rng = np.random.default_rng(3)
    sessions = ([("lora", 0)] if not mixed else
                [(names[4], 0), ("lora", 1), (BASE_ID, 2), ("prefix", 3), ("roboadapter", 5)])
    steps = 12
    refs = {i: _reference(files, None if a == BASE_ID else a) for i, (a, _) in enumerate(sessions)}
    worst_per_step = []
    for t in range(steps + max(s for _, s in sessions)):
        live = [(i, a, t - start) for i, (a, start) in enumerate(sessions) if 0 <= t - start < steps]
        if not live:
            continue
        obs = {i: observation(rng) for i, _, _ in live}
        replies = server.act([_request(a, f"s{i}", step, obs[i]) for i, a, step in live])
        worst = 0.0
        for (i, a, step), reply in zip(live, replies):
            assert (reply.session_id, reply.step, reply.adapter_id) == (f"s{i}", step, a)
            worst = max(worst, _diff(reply.action, refs[i].act(step, *obs[i]).action))
        worst_per_step.append(worst)
    assert server.engine.reencoded_frames == 0           # every step reused its session's kept tokens
    if mixed:
        assert server.engine.forms.pool_builds > 0                          # the AdapterPool path ran
    else:
        assert server.engine.forms.pool is None and server.engine.forms.merged  # the merged-LoRA path only
    print(f"\nsteps ({'mixed' if mixed else 'one adapter'}): max |server - model| per batch = "
          + " ".join(f"{w:.1e}" for w in worst_per_step))
    assert max(worst_per_step) <= TOL


def test_hot_swapped_version_serves_its_own_weights(files, tmp_path):
    """Version 1 is used (merged-LoRA weights and a pool slot exist for it), then the file is
    replaced: version 2 (same kind and shapes, other values), then version 3 (another kind).
    Every path must answer with the new version's outputs: single-adapter batches, mixed
    batches, and a session continued across the swap (its kept frames re-encoded)."""
    atomic_copy(files["spare"] / "lora.safetensors", tmp_path / "a.safetensors")
    server = _server(files, tmp_path, ["prefix"])
    rng = np.random.default_rng(4)
    probe = [observation(rng) for _ in range(2)]
    history = [observation(rng) for _ in range(10)]

    def serve_all(version: int, start: int, stop: int) -> dict:
        """The long session's steps start..stop-1 alone, then a single-adapter batch and a mixed one."""
        for step in range(start, stop):
            reply = server.act([_request("a", "long", step, history[step])])[0]
            assert reply.adapter_version == version
            out["long"].append(reply.action)
        single = server.act([_request("a", f"one{version}", 0, probe[0])])[0]
        mixed = server.act([_request("a", f"mix{version}", 0, probe[1]), _request("prefix", f"p{version}", 0, probe[0])])
        assert single.adapter_version == mixed[0].adapter_version == version
        return {"single": single.action, "mixed": mixed[0].action}

    def expected(name: str, stop: int) -> dict:
        long = _reference(files, name)
        return {"long": [long.act(s, *history[s]).action for s in range(stop)],
                "single": _reference(files, name).act(0, *probe[0]).action,
                "mixed": _reference(files, name).act(0, *probe[1]).action}

    out = {"long": []}
    got = {1: serve_all(1, 0, 4)}
    assert ("a", 1) in server.engine.forms.merged and ("a", 1) in server.engine.forms.pool
    want = {1: expected("lora", 4)}
    worst = max(_diff(got[1][k], want[1][k]) for k in ("single", "mixed"))
    worst = max([worst] + [_diff(a, b) for a, b in zip(out["long"], want[1]["long"])])

    for version, name, start, stop in ((2, "lora_v2", 4, 7), (3, _name(KINDS[4]), 7, 10)):
        atomic_copy(files["spare"] / f"{name}.safetensors", tmp_path / "a.safetensors")
        server.store.poll_once()
        assert server.store.resolve("a").version == version
        before = server.engine.reencoded_frames
        got[version] = serve_all(version, start, stop)
        assert server.engine.reencoded_frames - before == min(start, 7)   # the long session's window, re-encoded
        want[version] = expected(name, stop)
        # the new version really differs from the one before it, for every probe
        changed = min(_diff(want[version][k], want[version - 1][k]) for k in ("single", "mixed"))
        changed = min(changed, _diff(want[version]["long"][start], expected(
            "lora" if version == 2 else "lora_v2", start + 1)["long"][start]))
        assert changed >= EFFECT, (version, changed)
        worst = max([worst] + [_diff(got[version][k], want[version][k]) for k in ("single", "mixed")]
                    + [_diff(out["long"][s], want[version]["long"][s]) for s in range(start, stop)])
    print(f"\nhot swap v1 -> v2 -> v3: max |server - model| = {worst:.2e}")
    assert worst <= TOL


def test_drain_answers_every_queued_request_then_refuses_new_ones(files, tmp_path):
    """What SIGTERM runs after the loop stops: queued requests are computed, later ones refused."""
    server = _server(files, tmp_path, [])
    rng = np.random.default_rng(5)
    queued = [FakeQuery(encode(_request(BASE_ID, f"d{i}", 0, observation(rng)))) for i in range(3)]
    for q in queued:
        server.batcher.submit(q)
    assert server.batcher.drain(timeout_s=30.0) == 0
    assert all(isinstance(decode(q.data, (ActReply, ErrorReply)), ActReply) for q in queued)
    late = FakeQuery(encode(_request(BASE_ID, "late", 0, observation(rng))))
    server.batcher.submit(late)
    reply = decode(late.data, (ActReply, ErrorReply))
    assert isinstance(reply, ErrorReply) and reply.code == "shutting_down"


def test_pool_stays_within_its_byte_budget(files, tmp_path):
    """Mixed batches over more adapters than the pool's MiB allow: the least recently used
    leave the pool, each batch still gets every adapter it needs, results stay exact."""
    names = [_name(m) for m in KINDS[:4]]
    server = _server(files, tmp_path, names)
    server.engine.forms.background_builds = False                          # each rebuild in line, before its batch
    rng = np.random.default_rng(7)
    sizes = {n: server.store.resolve(n).weights.nbytes for n in names}
    server.engine.forms.pool_bytes = max(sizes.values()) * 2 + 1          # about two adapters
    for step, pair in enumerate([names[:2], names[2:], names[1:3], names[:2]]):
        obs = [observation(rng) for _ in pair]
        replies = server.act([_request(a, f"p{step}_{i}", 0, o) for i, (a, o) in enumerate(zip(pair, obs))])
        members = server.engine.forms.members
        assert set(pair) <= {k[0] for k in members}
        assert sum(w.nbytes for w in members.values()) <= server.engine.forms.pool_bytes
        for a, o, reply in zip(pair, obs, replies):
            assert reply.adapter_id == a
            assert _diff(reply.action, _reference(files, a).act(0, *o).action) <= TOL


def test_a_new_layout_runs_apart_while_the_pool_rebuilds_in_the_background(files, tmp_path):
    """A version whose tensors the pool's layout lacks does not hold up its batch: its rows run
    as a pass of their own while the pool is rebuilt on another thread, and from the batch
    after the build lands it is served from the pool. Every reply equals the plain model."""
    names = [_name("lora"), _name("prefix"), _name("bottleneck")]
    server = _server(files, tmp_path, names)
    engine, rng = server.engine, np.random.default_rng(11)

    def batch(adapters: list[str], tag: str) -> None:
        _batch_matches_plain(server, files, rng, adapters, tag)

    batch([names[0], BASE_ID], "first")                 # the first pool: built in line (LoRA's layout)
    assert engine.forms.pool_builds == 1 and engine.rows_apart == 0
    batch([names[0], names[1]], "new")                  # prefix tensors: not in the layout
    assert engine.rows_apart == 1 and engine.forms.building is not None
    assert (names[1], 1) not in engine.forms.pool
    assert engine.forms.wait_for_build(timeout_s=30.0) and engine.forms.building.error is None
    batch([names[0], names[1], names[2]], "landed")     # lands first; bottleneck now runs apart in turn
    assert (names[1], 1) in engine.forms.pool and engine.forms.pool_builds == 2 and engine.rows_apart == 2
    assert engine.forms.wait_for_build(timeout_s=30.0)
    batch([names[2], names[1], names[0]], "all")
    assert all((n, 1) in engine.forms.pool for n in names) and engine.forms.pool_builds == 3 and engine.rows_apart == 2



def test_a_background_build_keeps_only_members_untouched_while_it_ran(files, tmp_path, monkeypatch):
    """While a build runs, the serving loop goes on changing the old pool: here two members
    leave it for others (LRU victims) and one comes back into another slot, all before the
    build copies the slots. The build lands without trusting those copies, nor a newcomer
    let go meanwhile; every reply still equals the plain model."""
    import threading

    from server.engine.pool_build import PoolBuild

    lora, prefix, bottleneck, lora2, both = _name("lora"), _name("prefix"), _name("bottleneck"), "lora_v2", \
        _name("lora+prefix+bottleneck")
    server = _server(files, tmp_path, [lora, prefix, bottleneck, lora2, both])
    engine, rng = server.engine, np.random.default_rng(13)
    go, build = threading.Event(), PoolBuild._build
    monkeypatch.setattr(PoolBuild, "_build", lambda self, *a: (go.wait(30.0), build(self, *a)))

    def batch(adapters: list[str], tag: str) -> None:
        _batch_matches_plain(server, files, rng, adapters, tag)

    engine.forms.pool_capacity = 2
    batch([lora, bottleneck], "first")                  # the first pool (in line): two slots, both taken
    engine.forms.pool_capacity = 4
    batch([lora, prefix, both], "start")                # prefix tensors: a build starts, held back until `go`
    assert engine.forms.building is not None and {(lora, 1), (bottleneck, 1)} <= set(engine.forms.building.members)
    engine.release(both, 1)                             # a newcomer let go (the store unloaded it)
    batch([lora, lora2], "during")                      # no free slot: bottleneck's goes to the other LoRA
    batch([lora2, bottleneck], "back")                  # bottleneck comes back, into LoRA's slot
    assert (lora, 1) not in engine.forms.pool and (bottleneck, 1) in engine.forms.pool
    go.set()                                            # the build copies the slots as they are now
    assert engine.forms.wait_for_build(timeout_s=30.0)
    batch([bottleneck, prefix], "landed")
    assert engine.forms.pool_builds == 2 and (both, 1) not in engine.forms.pool
    assert all((n, 1) in engine.forms.pool for n in (prefix, bottleneck, lora2))


def test_a_cached_mix_is_not_served_from_a_slot_written_since(files, tmp_path):
    """A mix's per-row view is cached; when one of its slots goes to another adapter, the next
    batch of that mix must not read it through the cached view (views of untouched slots may
    stay cached)."""
    lora, bottleneck, lora2 = _name("lora"), _name("bottleneck"), "lora_v2"
    server = _server(files, tmp_path, [lora, bottleneck, lora2])
    engine, rng = server.engine, np.random.default_rng(17)
    engine.forms.pool_capacity = 2

    def batch(adapters: list[str], tag: str) -> None:
        _batch_matches_plain(server, files, rng, adapters, tag)

    batch([lora, bottleneck], "a")               # a pool of two slots; this mix's view is cached
    batch([lora, lora2], "b")                    # the other LoRA takes the bottleneck's slot
    assert (bottleneck, 1) not in engine.forms.pool and engine.forms.pool_builds == 1
    batch([lora, bottleneck], "c")               # the first mix again
