"""tail-sim: episode runner back ends, the run CLI and its fault handling.

The server tests start the real `tail-serve` on a free loopback port (multicast scouting
off) with a small random base and an adapter file made here, and run real LIBERO episodes.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from bench.testkit import ServerProcess

os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
TAIL_SIM = [sys.executable, "-m", "sim_client.cli"]


def _small_model(seed: int = 0):
    import torch

    from policy.config import preset
    from policy.model import TAILPolicy

    torch.manual_seed(seed)
    return TAILPolicy(preset("small")).eval()


def test_local_policy_keeps_the_server_window_and_acts_with_the_top_mode():
    import torch

    from sim_client.episode import LocalPolicy

    model = _small_model()
    policy = LocalPolicy(model)
    instruction = "put the black bowl on the plate"
    policy.start_episode("s", instruction)
    rng = np.random.default_rng(0)
    frames = [(rng.integers(0, 255, (2, 128, 128, 3), dtype=np.uint8),
               rng.normal(size=9).astype(np.float32)) for _ in range(9)]
    actions = [policy.act(i, im, st).action for i, (im, st) in enumerate(frames)]
    assert len(policy._window) == model.cfg.context == 8
    # the same action from one batched forward over the last 8 frames
    with torch.inference_mode():
        last = frames[-8:]
        images = torch.stack([torch.from_numpy(im).permute(0, 3, 1, 2).float() / 255 for im, _ in last])[None]
        state = torch.stack([torch.from_numpy(st) for _, st in last])[None]
        task = model.encode_task(model.tokenize([instruction]))
        dist = model.decode(model.encode_steps(images, state, task))
        expected = model.act_from(dist)[0].numpy()
    np.testing.assert_allclose(actions[-1], expected, atol=1e-5)
    # deterministic: a fresh episode with the same frames gives the same actions
    policy.start_episode("s2", instruction)
    again = [policy.act(i, im, st).action for i, (im, st) in enumerate(frames)]
    np.testing.assert_array_equal(np.stack(actions), np.stack(again))


def test_run_without_server_fails_fast_with_a_clear_message(tmp_path):
    from tail_client.zenoh_config import free_port

    port = free_port()
    start = time.monotonic()
    proc = subprocess.run(TAIL_SIM + ["run", "--suite", "spatial", "--tasks", "0", "--episodes", "1",
                                      "--port", str(port), "--server-wait", "1.5",
                                      "--mcap-dir", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    elapsed = time.monotonic() - start
    assert proc.returncode == 3, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("tail-sim run: no tail-serve reachable") and f"/{port}.sock" in last
    assert "Traceback" not in proc.stderr
    assert elapsed < 60
    assert not list(tmp_path.glob("*.mcap"))


@pytest.mark.parametrize("argv, message", [
    (["run", "--suite", "nope"], "unknown suite"),
    (["run", "--suite", "spatial", "--tasks", "9"], "has tasks 0-7"),
    (["run", "--suite", "spatial", "--episodes", "0"], "--episodes"),
    (["run", "--suite", "spatial", "--zenoh-config", "/no/such.json5"], "does not exist"),
])
def test_run_rejects_bad_input_in_one_line(argv, message, capsys):
    from sim_client import cli

    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


# ---------------------------------------------------------------- through a real tail-serve

@dataclass
class Served:
    base: Path
    adapters: Path
    fingerprint: str
    root: Path

    def server(self, tag: str, adapters: Path | None = None) -> tuple[ServerProcess, str, str]:
        """A fresh tail-serve on a socket of its own; -> (process, namespace, endpoint)."""
        from tail_client.zenoh_config import free_port, local_endpoint

        port = free_port()
        namespace = f"tsim{os.getpid()}{tag}"
        proc = ServerProcess(self.base, adapters or self.adapters, port, self.root / f"serve-{tag}.log",
                             namespace=namespace).start()
        return proc, namespace, local_endpoint(port)


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Served:
    from bench.testkit import make_adapter, make_base

    root = tmp_path_factory.mktemp("served")
    model, fingerprint = make_base(root / "base.safetensors")
    (root / "adapters").mkdir()
    make_adapter(root / "adapters" / "spatial.safetensors", model, fingerprint)
    return Served(root / "base.safetensors", root / "adapters", fingerprint, root)


@pytest.fixture(scope="module")
def cli_server(served):
    proc, namespace, endpoint = served.server("cli")
    yield namespace, endpoint
    proc.stop()


@pytest.fixture(scope="module")
def env():
    from sim_client.env import TaskEnv
    from sim_client.suites import get_task

    task_env = TaskEnv(get_task("spatial", 0))
    yield task_env
    task_env.close()


def _run_args(namespace: str, endpoint: str, mcap_dir: Path, max_steps: int) -> list[str]:
    return TAIL_SIM + ["run", "--suite", "spatial", "--tasks", "0", "--episodes", "1", "--adapter", "spatial",
                       "--episode-steps", str(max_steps), "--namespace", namespace, "--connect", endpoint,
                       "--mcap-dir", str(mcap_dir), "--server-wait", "60", "--json"]


def _wait_for_steps(path: Path, steps: int, timeout_s: float = 180.0) -> None:
    from sim_client.recording.mcap_inspect import inspect_mcap

    deadline = time.monotonic() + timeout_s
    while not (path.is_file() and inspect_mcap(path).steps >= steps):
        assert time.monotonic() < deadline, f"{path} never reached {steps} steps"
        time.sleep(0.2)


@pytest.mark.slow
def test_twenty_step_episode_through_tail_serve_writes_mcap(served, cli_server, tmp_path):
    from mcap.reader import make_reader

    from sim_client.recording.mcap_inspect import inspect_mcap
    from sim_client.recording.mcap_log import (CALIBRATION_TOPICS, EVENTS_TOPIC, LOG_TOPIC, PER_STEP_TOPICS,
                                               RESULT_TOPIC, TF_TOPIC)

    namespace, endpoint = cli_server
    proc = subprocess.run(_run_args(namespace, endpoint, tmp_path, 20), cwd=REPO,
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["overall"]["episodes"] == 1 and summary["overall"]["not_evaluated"] == 0
    assert summary["base_fingerprint"] == served.fingerprint
    # the served file's sha256 prefix, for an auditor (read after the run: it loads on first use)
    digest = hashlib.sha256((served.adapters / "spatial.safetensors").read_bytes()).hexdigest()[:16]
    assert summary["adapter_fingerprint"] == digest
    assert "task" in proc.stdout and "p99 ms" in proc.stdout
    (episode,) = summary["episodes"]
    assert episode["status"] in ("success", "policy_failure") and episode["adapter_version"] == "1"
    steps = episode["steps"]
    assert steps == 20 or episode["success"]
    path = Path(episode["mcap_path"])
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for _, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/policy/timing":
                timing = json.loads(message.data)
                assert timing["backend"] == "remote" and timing["adapter_version"] == "1"
                assert timing["server_latency_ms"] > 0 and timing["client_latency_ms"] >= timing["server_latency_ms"]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["tail.episode"]
    assert counts == {**{t: steps for t in PER_STEP_TOPICS}, RESULT_TOPIC: 1, TF_TOPIC: steps, LOG_TOPIC: 3,
                      EVENTS_TOPIC: 1, **{t: 1 for t in CALIBRATION_TOPICS}}
    assert episode["events"]["target"] == "akita_black_bowl_1" and len(episode["events"]["target_start"]) == 3
    assert meta["base_fingerprint"] == served.fingerprint and meta["adapter_version"] == "1"
    assert meta["init_index"] == "40" and meta["suite"] == "spatial"
    assert inspect_mcap(path).valid
    assert json.loads((tmp_path / "summary.json").read_text())["overall"] == summary["overall"]


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_finishes_the_episode_file_local_back_end(served, tmp_path, signum):
    """`tail-sim run` with the in-process back end (no server), interrupted mid-episode by Ctrl-C or a
    SIGTERM: either way its worker stops after the step and leaves no process behind."""
    from sim_client.recording.mcap_inspect import inspect_mcap

    args = TAIL_SIM + ["run", "--suite", "spatial", "--tasks", "0", "--episodes", "2", "--episode-steps", "200",
                       "--local-base", str(served.base), "--local-adapter",
                       str(served.adapters / "spatial.safetensors"), "--mcap-dir", str(tmp_path), "--json"]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_steps(tmp_path / "spatial_t0_init40_ep0.mcap", 3)
        os.kill(proc.pid, signum)  # the parent forwards a SIGINT to its worker
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    # what it says is what it does: the running episode stops after its step, none is "finished"
    assert "each running episode stops after its current step" in err and "finishing the episodes" not in err
    assert "tail-sim: worker 0: building the LIBERO env of task 0" in err
    assert "not evaluated: 2 interrupted (stopped by Ctrl-C, not policy failures)" in out
    assert "server or run problems" not in out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["interrupted"] and summary["base_fingerprint"] == served.fingerprint
    assert [e["status"] for e in summary["episodes"]] == ["interrupted", "interrupted"]
    assert summary["episodes"][1]["failure_reason"] == "interrupted before it started"
    report = inspect_mcap(tmp_path / "spatial_t0_init40_ep0.mcap")
    assert report.valid, report.errors
    assert report.result["status"] == "interrupted" and report.result["steps"] >= 3
    assert report.metadata["tail.episode"]["backend"] == "local"
    assert not (tmp_path / "spatial_t0_init41_ep1.mcap").exists()


def _recorder(path: Path, env):
    from sim_client.recording.mcap_log import EpisodeInfo, EpisodeRecorder

    task = env.task
    return EpisodeRecorder(path, EpisodeInfo(suite=task.suite, task_index=task.index, task_name=task.name,
                                             instruction=task.language, adapter_id="spatial", init_index=40))


def _after_steps(recorder, steps: int, action) -> threading.Thread:
    def watch():
        while recorder.steps_logged < steps:
            time.sleep(0.02)
        action()
    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


@pytest.mark.slow
def test_server_gone_mid_episode_is_recorded_as_server_gone(served, env, tmp_path):
    from sim_client.episode import RemotePolicy, run_episode
    from sim_client.recording.mcap_inspect import inspect_mcap
    from tail_client.client import RetryConfig

    server, namespace, endpoint = served.server("gone")
    policy = RemotePolicy("spatial", namespace, [endpoint], timeout_s=1.0,
                          retry=RetryConfig(attempts=3, backoff_s=0.2))
    try:
        policy.wait_for_server(60)
        recorder = _recorder(tmp_path / "gone.mcap", env)
        _after_steps(recorder, 3, server.proc.kill)  # SIGKILL: no goodbye from the server
        start = time.monotonic()
        report = run_episode(env, policy, 40, 200, recorder)
    finally:
        policy.close()
        server.stop()
    assert report.status == "server_gone" and not report.success
    assert "stopped answering" in report.failure_reason and report.steps >= 3
    assert time.monotonic() - start < 120
    inspected = inspect_mcap(tmp_path / "gone.mcap")
    assert inspected.valid, inspected.errors
    assert inspected.result["status"] == "server_gone" and inspected.steps == report.steps


@pytest.mark.slow
def test_restarted_server_resumes_the_episode_with_the_same_window(served, env, tmp_path):
    """Kill the server after 4 steps and start a new one on the same socket: the client
    retries, rebuilds the session by replaying its last frames, and every action equals
    what the local back end computes from the same observations (same 8-step window)."""
    from mcap.reader import make_reader

    from sim_client.episode import LocalPolicy, RemotePolicy, run_episode
    from tail_client.client import RetryConfig
    from tail_client.zenoh_config import socket_path

    server, namespace, endpoint = served.server("restart")
    policy = RemotePolicy("spatial", namespace, [endpoint], timeout_s=2.0,
                          retry=RetryConfig(attempts=30, backoff_s=0.25, max_backoff_s=1.0))
    holder = {"server": server}

    def restart():
        server.proc.kill()
        server.proc.wait()
        holder["server"] = ServerProcess(served.base, served.adapters, int(socket_path(endpoint).stem),
                                         served.root / "serve-restart2.log", namespace=namespace).start()
    try:
        policy.wait_for_server(60)
        recorder = _recorder(tmp_path / "restart.mcap", env)
        _after_steps(recorder, 4, restart)
        report = run_episode(env, policy, 40, 12, recorder)
    finally:
        policy.close()
        holder["server"].stop()
        server.stop()
    assert report.status == "policy_failure" and report.steps == 12, report.failure_reason
    assert report.retries >= 1
    frames, actions = _episode_frames(make_reader, tmp_path / "restart.mcap")
    local = LocalPolicy.from_files(str(served.base), str(served.adapters / "spatial.safetensors"))
    local.start_episode("check", env.task.language)
    expected = [local.act(i, im, st).action for i, (im, st) in enumerate(frames)]
    np.testing.assert_allclose(np.stack(actions), np.stack(expected), atol=1e-4)


@pytest.mark.slow
def test_fallback_then_hot_swapped_versions_are_logged_and_recorded(served, env, tmp_path, caplog):
    """The adapter is not served at first (fallback "base" answers), its file lands after 3
    steps (v1), a new file replaces it after 8 (v2): /policy/timing shows who answered each
    step and flags the unexpected version; the client logs both changes."""
    from mcap.reader import make_reader

    from policy.checkpoint import load_base
    from toolbox.files import atomic_copy
    from bench.testkit import make_adapter
    from sim_client.episode import RemotePolicy, run_episode

    folder = tmp_path / "adapters"
    folder.mkdir()
    model, _ = load_base(served.base)
    make_adapter(tmp_path / "v2.safetensors", model, served.fingerprint, seed=7)
    server, namespace, endpoint = served.server("swap", adapters=folder)
    policy = RemotePolicy("spatial", namespace, [endpoint], fallback_id="base")
    target = folder / "spatial.safetensors"
    try:
        policy.wait_for_server(60)
        recorder = _recorder(tmp_path / "swap.mcap", env)
        _after_steps(recorder, 3, lambda: atomic_copy(served.adapters / "spatial.safetensors", target))
        _after_steps(recorder, 8, lambda: atomic_copy(tmp_path / "v2.safetensors", target))
        with caplog.at_level("WARNING", logger="tail-sim"):
            report = run_episode(env, policy, 40, 16, recorder)
    finally:
        policy.close()
        server.stop()
    assert report.status == "policy_failure" and report.adapter_version == "2", report.failure_reason
    with open(tmp_path / "swap.mcap", "rb") as f:
        timing = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/policy/timing"])]
    answered = [(t["adapter_id"], t["adapter_version"]) for t in timing]
    segments = [who for i, who in enumerate(answered) if i == 0 or answered[i - 1] != who]
    assert segments == [("base", "1"), ("spatial", "1"), ("spatial", "2")], answered
    assert answered[:3] == [("base", "1")] * 3
    assert not any(t["version_mismatch"] for t in timing if t["adapter_version"] == "1")
    assert all(t["version_mismatch"] and t["expected_adapter_version"] == "1"
               for t in timing if t["adapter_version"] == "2")
    assert report.version_mismatches == answered.count(("spatial", "2"))
    messages = [r.message for r in caplog.records]
    assert any("asking base until it is served" in m for m in messages)
    assert any("adapter spatial is served now" in m for m in messages)
    assert sum("answered with version 2, expected 1" in m for m in messages) == 1


def _episode_frames(make_reader, path: Path):
    from sim_client.recording.mcap_log import CAMERA_TOPICS, MessageDecoder, decode_image

    decode = MessageDecoder()
    images: dict[int, list] = {}
    states, actions = [], []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            msg = decode(schema, channel, message.data)
            if channel.topic in CAMERA_TOPICS:
                img = decode_image(msg)
                images.setdefault(message.log_time, []).append((channel.topic, img))
            elif channel.topic == "/observation/state":
                states.append(np.array(msg["joint_states"] + msg["gripper_states"], dtype=np.float32))
            elif channel.topic == "/action":
                actions.append(np.array(msg["action"]))
    views = [np.stack([img for _, img in sorted(v, key=lambda x: "eye_in_hand" in x[0])])
             for _, v in sorted(images.items())]
    return list(zip(views, states)), actions

