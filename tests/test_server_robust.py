"""tail-serve's failure containment in-process: decode bounds, isolated batches, quarantine,
bounded sessions, loader limits (real model, real files; no Zenoh)."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from toolbox.files import atomic_copy
from bench import fuzz_cases
from server.scheduling.arrivals import Arrivals
from server.scheduling.batcher import Batcher
from server.engine.engine import Engine
from server.wire.sessions import Frame, SessionTable
from server.store.store import AdapterRejected, AdapterStore, safetensors_loader
from bench.testkit import make_adapter, make_base
from tail_client.protocol import ActReply, ErrorReply, ProtocolError, decode, encode
from tests.server_fixtures import FakeQuery, request

REPO = Path(__file__).resolve().parent.parent




def test_decode_raises_only_protocol_errors():
    """Every fuzz case decodes or raises ProtocolError (one line): nothing else escapes."""
    kinds = {}
    for kind, payload in fuzz_cases.cases(3, 3000, 32, ("base", "a")):
        try:
            decode(payload)
            kinds[kind] = "ok"
        except ProtocolError as exc:
            assert "\n" not in str(exc)
    assert "int_5000_digits" not in kinds and "json_depth_30000" not in kinds and "shape_0_1e30" not in kinds


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("robust")
    model, fp = make_base(root / "base.safetensors")
    spare = root / "spare"
    spare.mkdir()
    for name, seed in (("good", 1), ("bad_v1", 2), ("bad_v2", 3)):
        make_adapter(spare / f"{name}.safetensors", model, fp, "lora", seed=seed)
    return {"root": root, "model": model, "fp": fp, "spare": spare}


def _batcher(files, folder: Path) -> Batcher:
    model = files["model"]
    store = AdapterStore(folder, safetensors_loader(files["fp"], torch.float32, model.cfg), files["fp"], settle_s=0.0)
    store.initial_scan()
    return Batcher(Engine(model, torch.float32), store, SessionTable(context=model.cfg.context), "t")


def _run(batcher: Batcher, requests) -> list:
    queries = [FakeQuery(encode(r)) for r in requests]
    for q in queries:
        batcher.submit(q)
    batcher._process([batcher.queue.popleft() for _ in queries])
    return [decode(q.data, (ActReply, ErrorReply)) for q in queries]


def test_a_failing_adapter_fails_only_its_rows_and_is_quarantined(files, tmp_path):
    atomic_copy(files["spare"] / "good.safetensors", tmp_path / "good.safetensors")
    atomic_copy(files["spare"] / "bad_v1.safetensors", tmp_path / "bad.safetensors")
    b = _batcher(files, tmp_path)
    rng = np.random.default_rng(0)
    _run(b, [request("bad", "warm", 0, rng)])                         # bad v1 serves
    atomic_copy(files["spare"] / "bad_v2.safetensors", tmp_path / "bad.safetensors")
    b.store.poll_once()
    assert b.store.resolve("bad").version == 2
    real_run = b.engine.run

    def run(works):   # version 2 of "bad" breaks the forward pass whenever it is in a batch
        if any(w.entry.adapter_id == "bad" and w.entry.version == 2 for w in works):
            raise RuntimeError("shape mismatch in a kernel")
        return real_run(works)

    b.engine.run = run
    replies = _run(b, [request("good", "g0", 0, rng), request("bad", "b0", 0, rng),
                       request("base", "z0", 0, rng), request("bad", "b1", 0, rng)])
    assert [type(r).__name__ for r in replies] == ["ActReply", "ErrorReply", "ActReply", "ErrorReply"]
    assert {r.code for r in replies[1::2]} == {"adapter_invalid"} and "quarantined" in replies[1].message
    assert replies[1].session_id == "b0" and replies[3].step == 0
    assert b.store.resolve("bad").version == 3                       # v1's weights, as a new version
    again = _run(b, [request("bad", "b2", 0, rng), request("good", "g0", 1, rng)])
    assert all(isinstance(r, ActReply) for r in again) and again[0].adapter_version == 3


def test_a_request_that_breaks_compute_fails_alone(files, tmp_path):
    b = _batcher(files, tmp_path)
    rng = np.random.default_rng(1)
    real_run = b.engine.run

    def run(works):   # one session's input breaks the forward pass, whatever the adapter
        if any(w.session_id == "poison" for w in works):
            raise ValueError("bad input")
        return real_run(works)

    b.engine.run = run
    replies = _run(b, [request("base", "ok0", 0, rng), request("base", "poison", 0, rng),
                       request("base", "ok1", 0, rng)])
    assert [type(r).__name__ for r in replies] == ["ActReply", "ErrorReply", "ActReply"]
    assert replies[1].code == "internal" and "bad input" in replies[1].message
    assert b.store.resolve("base").version == 1


def test_non_finite_action_is_an_error_reply_and_leaves_the_session(files, tmp_path):
    b = _batcher(files, tmp_path)
    rng = np.random.default_rng(2)
    first = request("base", "s", 0, rng)
    assert isinstance(_run(b, [first])[0], ActReply)
    huge = request("base", "s", 1, rng)
    huge.state = np.full(9, 1e25, np.float32)
    err = _run(b, [huge])[0]
    assert isinstance(err, ErrorReply) and err.code == "non_finite_action" and err.step == 1
    assert isinstance(_run(b, [request("base", "s", 1, rng)])[0], ActReply)   # step 1 again, sane


def test_sessions_bounded_in_bytes_idle_first():
    frame = Frame(np.zeros((2, 128, 128, 3), np.uint8), np.zeros(9, np.float32))
    one = frame.images.nbytes + frame.state.nbytes + 64 * 4
    table = SessionTable(context=8, max_bytes=10 * one)
    for i in range(30):
        table.commit(f"s{i}", 0, ("base", 1, ""), [torch.zeros(64)], [frame], now=float(i))
    assert len(table) == 10 and table.nbytes <= 10 * one and table.evicted == 20
    table.commit("s20", 1, ("base", 1, ""), [torch.zeros(64)] * 2, [frame] * 2, now=99.0)  # s20 used again
    table.commit("new", 0, ("base", 1, ""), [torch.zeros(64)], [frame], now=100.0)
    assert "s20" in table._sessions and "s21" not in table._sessions           # the idle ones went
    batch = torch.zeros(16, 64)
    table.commit("view", 0, ("base", 1, ""), [batch[3]], [frame])
    assert table._sessions["view"].tokens[0].untyped_storage().nbytes() == 64 * 4   # not the whole batch


def test_arrivals_forget_sessions_that_left():
    a = Arrivals()
    for i in range(1000):
        a.replied(f"s{i}", 0.0)
        a.arrived(f"s{i}", 0.001)       # prompt
        a.replied(f"s{i}", 0.002)
    assert len(a) == 2000
    a.forget(100.0)
    assert len(a) == 0


def _rewrite_meta(src: Path, dst: Path, edit) -> None:
    from toolbox.safetensors_io import read_file, save_file

    tensors, meta = read_file(src)
    edit(meta)
    save_file(dst, tensors, meta)


def test_loader_checks_the_served_config_not_the_declared_one(files, tmp_path):
    """A self-consistent adapter for another config, with the real fingerprint copied in."""
    from policy.model import TAILPolicy

    other = TAILPolicy(dataclasses.replace(files["model"].cfg, film_hidden=2 * files["model"].cfg.film_hidden))
    path = make_adapter(tmp_path / "wrong.safetensors", other, files["fp"], "lora")
    load = safetensors_loader(files["fp"], torch.float32, files["model"].cfg)
    with pytest.raises(AdapterRejected, match="another config.*film_hidden"):
        load(path, path.read_bytes())
    good = files["spare"] / "good.safetensors"
    assert load(good, good.read_bytes()).weight_bytes > 0


def test_metadata_cannot_make_the_loader_allocate(files, tmp_path):
    """film_hidden 16384 declared in a small file: refused without building 1 GB of fusion."""
    path = tmp_path / "huge.safetensors"
    _rewrite_meta(files["spare"] / "good.safetensors", path,
                  lambda m: m["base_config"].update(film_hidden=16384) or m["config"].update(train_fusion_head=True))
    code = ("import resource, sys\nfrom adapters.file import AdapterFileError, load_adapter\n"
            "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            "try:\n    load_adapter(sys.argv[1])\nexcept AdapterFileError as e:\n    print('refused', e)\n"
            "print(json.dumps((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024))\n")
    out = subprocess.run([sys.executable, "-c", "import json\n" + code, str(path)], cwd=REPO, capture_output=True,
                         text=True, timeout=120, check=True).stdout.splitlines()
    assert out[0].startswith("refused") and "shape" in out[0], out
    assert json.loads(out[-1]) < 100, f"loader grew by {out[-1]} MB"


def test_zenoh_error_reply_is_a_retryable_timeout_not_bad_reply():
    """Zenoh answers a get whose queryable did not reply in time with its own error reply."""
    from tail_client.client import PolicyClient, PolicyError
    from tail_client.protocol import Keys

    class _Err:
        ok, err = None, type("E", (), {"payload": type("P", (), {"to_bytes": lambda _s: b"Timeout"})()})()

    client = object.__new__(PolicyClient)
    client.keys, client.timeout_s = Keys("tail"), 1.0
    client.session = type("S", (), {"get": lambda _s, key, timeout=None, **kwargs: iter([_Err()])})()
    with pytest.raises(PolicyError) as info:
        client.act(request("base", "s", 0, np.random.default_rng(0)), replica="r0")
    assert info.value.code == "timeout" and "Timeout" in info.value.message


def test_absurd_adapter_hyperparameters_are_refused(files, tmp_path):
    """4,096 prefix tokens of rank 1 is a small file, but 4,096 x 2 widths per site when served."""
    from adapters import AdapterConfig, AdapterSet
    from adapters.file import save_adapter

    from adapters.file import AdapterFileError, FORMAT, FORMAT_VERSION
    from toolbox.safetensors_io import save_file

    cfg = AdapterConfig.from_method("prefix")
    cfg = dataclasses.replace(cfg, prefix=dataclasses.replace(cfg.prefix, n_tokens=4096, rank=1))
    path = tmp_path / "wide.safetensors"
    aset = AdapterSet(files["model"], cfg)
    with pytest.raises(AdapterFileError, match="widest layer"):   # the project's writer refuses it
        save_adapter(path, aset, files["fp"])
    tensors = {k: v.detach() for k, v in aset.named_tensors().items()}
    save_file(path, tensors, {"format": FORMAT, "format_version": FORMAT_VERSION, "kinds": ["prefix"],
                              "config": cfg.to_dict(), "base_fingerprint": files["fp"],
                              "base_config": files["model"].cfg.to_dict(),
                              "targets": sorted({k.rsplit(".", 2)[0] for k in aset.names})})
    load = safetensors_loader(files["fp"], torch.float32, files["model"].cfg)
    with pytest.raises(AdapterRejected, match="widest layer"):
        load(path, path.read_bytes())


def test_an_evicted_adapter_whose_file_became_a_link_out_is_not_read(files, tmp_path):
    """The version in memory keeps serving; reloading it later refuses what the name now is."""
    import os

    atomic_copy(files["spare"] / "good.safetensors", tmp_path / "a.safetensors")
    b = _batcher(files, tmp_path)
    store = b.store
    assert store.resolve("a").version == 1
    (tmp_path / "a.safetensors").unlink()
    os.symlink("/etc/passwd", tmp_path / "a.safetensors")
    store._entries["a"] = dataclasses.replace(store._entries["a"], weights=None)     # as if evicted
    with pytest.raises(AdapterRejected, match="outside the adapter folder") as info:
        store.resolve("a")
    assert "root" not in str(info.value)


def test_an_evicted_or_expired_session_says_so(files, tmp_path):
    b = _batcher(files, tmp_path)
    b.sessions = SessionTable(context=files["model"].cfg.context, max_sessions=2, ttl_s=60)
    rng = np.random.default_rng(0)
    for sid in ("s0", "s1", "s2"):                                        # s0 is pushed out by s2
        assert isinstance(_run(b, [request("base", sid, 0, rng)])[0], ActReply)
    err = _run(b, [request("base", "s0", 1, rng)])[0]
    assert isinstance(err, ErrorReply) and err.code == "bad_step", err
    assert "was evicted after step 0" in err.message and "holds 2 sessions" in err.message and "\n" not in err.message
    assert isinstance(_run(b, [request("base", "s0", 0, rng)])[0], ActReply)   # restarted: served again
    assert isinstance(_run(b, [request("base", "s0", 1, rng)])[0], ActReply)
    b.sessions.expire(now=1e12)
    err = _run(b, [request("base", "s0", 2, rng)])[0]
    assert err.code == "bad_step" and "expired after 60 s idle (at step 1)" in err.message, err.message
    err = _run(b, [request("base", "never", 3, rng)])[0]
    assert "unknown at step 3" in err.message
