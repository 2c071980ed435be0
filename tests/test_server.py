"""tail-serve against a real server process on loopback: act, hot swap, rejections, batching, bad input."""
from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from toolbox.files import atomic_copy
from bench.testkit import make_adapter, make_base
from tail_client.client import PolicyError
from tail_client.protocol import ActReply, ActRequest, ErrorReply, decode, encode
from tests.server_fixtures import request, served_folder

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    folder = root / "adapters"
    folder.mkdir()
    spare = root / "spare"
    spare.mkdir()
    model, fp = make_base(root / "base.safetensors")
    make_adapter(folder / "a.safetensors", model, fp, "lora", seed=1)
    make_adapter(folder / "b.safetensors", model, fp, "prefix", seed=2)
    make_adapter(folder / "c.safetensors", model, fp, "bottleneck", seed=3)
    make_adapter(spare / "a_v2.safetensors", model, fp, "lora", seed=11)
    make_adapter(spare / "a_v3.safetensors", model, fp, "lora+prefix+bottleneck", seed=12)
    other, other_fp = make_base(root / "other_base.safetensors", seed=7)
    make_adapter(spare / "foreign.safetensors", other, other_fp, "lora", seed=1)
    return {"root": root, "folder": folder, "spare": spare, "base": root / "base.safetensors", "fp": fp}


@pytest.fixture(scope="module")
def server(files):
    with served_folder(files["base"], files["folder"], files["root"] / "serve.log",
                       extra=["--max-wait-ms", "5"], replica_id="r0") as served:
        yield {"client": served.client, "proc": served.proc, "events": served.events, "port": served.port}
    proc = served.proc
    assert proc.stop() == 0, proc.log()[-2000:]   # stopped already: its exit code
    assert "stopped" in proc.log()


def _run_session(client, adapter, session, steps, rng, start=0):
    return [client.act(request(adapter, session, s, rng)) for s in range(start, start + steps)]


def test_serve_act_base_and_adapters(server):
    client, rng = server["client"], np.random.default_rng(0)
    actions = {}
    for adapter in ("base", "a", "b", "c"):
        replies = _run_session(client, adapter, f"act-{adapter}", 3, rng)
        assert all(r.adapter_id == adapter and r.adapter_version == 1 for r in replies)
        assert all(r.action.shape == (7,) and np.isfinite(r.action).all() for r in replies)
        assert replies[-1].replica_id == "r0" and replies[-1].server_ms > 0
        actions[adapter] = replies[0].action
    assert not np.allclose(actions["base"], actions["a"])  # the adapter changes the policy
    listing = {row["id"]: row for row in client.adapters()["adapters"]}
    assert listing["a"]["kinds"] == ["lora"] and listing["a"]["requests"] >= 3
    assert listing["base"]["fingerprint"] == server["client"].health()["base_fingerprint"][:16]


def _wait_event(events, predicate, start=0, timeout_s=15.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for e in list(events)[start:]:
            if predicate(e):
                return e
        time.sleep(0.05)
    raise AssertionError(f"no matching event; got {events[-5:]}")


def test_hot_swap_mid_stream_then_rejections_keep_old_version(server, files):
    client, events, rng = server["client"], server["events"], np.random.default_rng(1)
    folder, spare = files["folder"], files["spare"]
    step = 0
    first = client.act(request("a", "swap", step, rng))
    old_version = first.adapter_version
    atomic_copy(spare / "a_v2.safetensors", folder / "a.safetensors")
    deadline = time.monotonic() + 15
    while True:  # the same episode keeps stepping while the new version lands
        step += 1
        reply = client.act(request("a", "swap", step, rng))
        if reply.adapter_version > old_version or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert reply.adapter_version == old_version + 1
    new_version = reply.adapter_version
    _wait_event(events, lambda e: e["event"] == "replaced" and e["adapter_id"] == "a")

    # three bad files, each rejected with its reason; version new_version keeps answering
    good = (folder / "a.safetensors").read_bytes()
    truncated = files["root"] / "truncated.safetensors"
    truncated.write_bytes(good[: len(good) // 2])
    nan_file = files["root"] / "nan.safetensors"
    _write_nan_copy(folder / "a.safetensors", nan_file)
    for bad, words in ((truncated, "truncated"), (spare / "foreign.safetensors", "base"), (nan_file, "NaN")):
        seen = len(events)
        atomic_copy(bad, folder / "a.safetensors")
        event = _wait_event(events, lambda e, w=words: e["event"] == "rejected" and e["adapter_id"] == "a"
                            and w in e["reason"], start=seen)
        assert event["serving_version"] == new_version
        step += 1
        reply = client.act(request("a", "swap", step, rng))
        assert reply.adapter_version == new_version
    log = server["proc"].log()
    assert "adapter a rejected" in log and "adapter a replaced" in log

    # a good file after the bad ones publishes the next version (a different kind mix, too)
    atomic_copy(spare / "a_v3.safetensors", folder / "a.safetensors")
    _wait_event(events, lambda e: e["event"] == "replaced" and e["version"] == new_version + 1)
    step += 1
    assert client.act(request("a", "swap", step, rng)).adapter_version == new_version + 1


def _write_nan_copy(src: Path, dst: Path) -> None:
    from toolbox.safetensors_io import read_file, save_file

    tensors, meta = read_file(src)
    name = next(k for k, t in tensors.items() if t.is_floating_point() and t.numel() > 1)
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] = float("nan")
    save_file(dst, tensors, meta)


def test_batched_equals_unbatched(server):
    """Sessions for different adapters at different steps, sent concurrently, equal one-by-one replies."""
    client = server["client"]
    plan = [("base", 3), ("a", 5), ("b", 2), ("c", 9), ("a", 1), ("b", 4), ("c", 3), ("base", 6)]
    rng = np.random.default_rng(5)
    obs = {i: [request(ad, f"seq{i}", s, rng) for s in range(n)] for i, (ad, n) in enumerate(plan)}

    def run(prefix: str, i: int) -> list[ActReply]:
        out = []
        for req in obs[i]:
            req = ActRequest(req.adapter_id, f"{prefix}{i}", req.step, req.images, req.state, req.instruction)
            out.append(client.act(req))
        return out

    one_by_one = {i: run("single", i) for i in obs}
    assert max(r.batch_size for rs in one_by_one.values() for r in rs) == 1
    with ThreadPoolExecutor(len(plan)) as pool:
        together = dict(zip(obs, pool.map(lambda i: run("batched", i), obs)))
    assert max(r.batch_size for rs in together.values() for r in rs) > 1, "requests were never batched"
    diff = max(float(np.abs(a.action - b.action).max())
               for i in obs for a, b in zip(one_by_one[i], together[i]))
    assert diff <= 1e-5, diff


def test_malformed_requests_get_errors_and_server_keeps_answering(server):
    client, rng = server["client"], np.random.default_rng(2)
    replica = client.replicas()[0]
    good = request("a", "bad", 0, rng)

    def send(payload: bytes) -> ErrorReply:
        msg = decode(client.act_raw(payload, replica, timeout_s=10))
        assert isinstance(msg, ErrorReply), msg
        return msg

    cases = [
        (b"not a message", "bad_request", "TAIL"),
        (encode(good)[:-100], "bad_request", "truncated"),
        (encode(good) + b"\0" * (5 * 1024 * 1024), "bad_request", "cap"),
        (encode(ActRequest("a", "bad", 0, np.zeros((2, 64, 64, 3), np.uint8), good.state)), "bad_request", "128x128"),
        (_with_array(good, "images", np.zeros((2, 128, 128, 3), np.float32)), "bad_request", "uint8"),
        (_with_array(good, "state", np.full(9, np.nan, np.float32)), "bad_request", "NaN"),
        (encode(ActRequest("nope", "bad", 0, good.images, good.state)), "unknown_adapter", "nope"),
        (encode(ActRequest("a", "never-started", 4, good.images, good.state)), "bad_step", "unknown at step 4"),
    ]
    for payload, code, words in cases:
        err = send(payload)
        assert err.code == code and words in err.message, (code, words, err)
    client.act(good)
    client.act(request("a", "bad", 1, rng))
    for step, words in ((1, "repeated"), (5, "skips")):
        err = send(encode(ActRequest("a", "bad", step, good.images, good.state)))
        assert err.code == "bad_step" and words in err.message, err
    with pytest.raises(PolicyError, match="unknown_adapter"):
        client.act(request("missing", "x", 0, rng))
    health = client.health()
    assert health["status"] == "ok" and health["errors"] >= len(cases)
    assert client.act(request("a", "bad", 2, rng)).step == 2


def _with_array(req: ActRequest, name: str, value: np.ndarray) -> bytes:
    """An ActRequest whose `name` array is replaced without encode()'s own checks."""
    import json
    import struct

    data = encode(req)
    (n,) = struct.unpack_from("<I", data, 6)
    header = json.loads(data[10:10 + n])
    arrays = {"images": req.images, "state": req.state, name: value}
    header["arrays"] = [{"name": k, "dtype": v.dtype.str, "shape": list(v.shape)} for k, v in arrays.items()]
    body = json.dumps(header).encode()
    return struct.pack("<4sHI", b"TAIL", 1, len(body)) + body + b"".join(v.tobytes() for v in arrays.values())


def test_reset_starts_a_new_episode(server):
    client, rng = server["client"], np.random.default_rng(3)
    _run_session(client, "b", "reset", 3, rng)
    req = request("b", "reset", 0, rng)
    req.reset = True
    assert client.act(req).step == 0
    assert client.act(request("b", "reset", 1, rng)).step == 1


def test_a_session_alone_comes_to_be_served_by_its_step_graph(server, files):
    """A robot alone on its adapter: once the version's step graph is built (server/engine/step_graph.py,
    on the build thread) its steps are served by it, with the plain model's actions."""
    from sim_client.episode import LocalPolicy

    client, rng = server["client"], np.random.default_rng(11)
    ref = LocalPolicy.from_files(str(files["base"]), str(files["folder"] / "c.safetensors"))
    ref.start_episode("ref", "pick up the bowl")
    before = client.health()["graph_steps"]     # (this session is the only one running now)
    worst, step, by_graph = 0.0, 0, 0
    while step < 400 and by_graph < 10:
        req = request("c", "graph", step, rng)
        reply = client.act(req)
        assert (reply.adapter_id, reply.adapter_version, reply.batch_size) == ("c", 1, 1)
        worst = max(worst, float(np.abs(reply.action - ref.act(step, req.images, req.state).action).max()))
        step += 1
        if step % 10 == 0:
            by_graph = client.health()["graph_steps"] - before
    health = client.health()
    assert by_graph >= 10, health
    assert health["step_graphs"] >= 1 and health["graph_builds"] >= 1 and health["graph_failures"] == 0
    assert worst <= 1e-5, worst


def test_refuses_to_start_on_missing_or_corrupt_base_and_taken_port(files, server, tmp_path):
    import subprocess
    import sys

    def start(*args):
        return subprocess.run([sys.executable, "-m", "server.process.cli", *args], capture_output=True, text=True, timeout=120)

    out = start("--base", str(tmp_path / "nope.safetensors"), "--adapters", str(files["folder"]))
    assert out.returncode == 2 and "does not exist" in out.stderr and "Traceback" not in out.stderr
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(files["base"].read_bytes()[:1000])
    out = start("--base", str(corrupt), "--adapters", str(files["folder"]))
    assert out.returncode == 1 and "truncated" in out.stderr and "Traceback" not in out.stderr
    out = start("--base", str(files["base"]), "--adapters", str(files["folder"]), "--port", str(server["port"]))
    assert out.returncode == 1 and "already in use" in out.stderr and "Traceback" not in out.stderr


def test_sigterm_drains_in_flight_requests(server):
    """Runs last: SIGTERM while 8 clients step; every request gets an answer, none times out."""
    client, proc = server["client"], server["proc"]
    outcomes: list[str] = []
    stop = threading.Event()

    def episode(i: int) -> None:
        rng, step = np.random.default_rng(100 + i), 0
        while not stop.is_set():
            try:
                client.act(request("abc"[i % 3], f"drain{i}", step, rng), timeout_s=10)
                outcomes.append("ok")
                step += 1
            except PolicyError as exc:
                outcomes.append(exc.code)
                if exc.code in ("no_replica", "timeout"):
                    return

    threads = [threading.Thread(target=episode, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    time.sleep(1.0)
    assert proc.stop() == 0
    stop.set()
    for t in threads:
        t.join(timeout=30)
    assert outcomes.count("ok") >= 8
    assert "timeout" not in outcomes, outcomes[-20:]
    assert set(outcomes) <= {"ok", "shutting_down", "no_replica"}, set(outcomes)
    assert "stopped" in proc.log()
