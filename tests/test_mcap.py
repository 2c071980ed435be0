"""MCAP recorder, inspector and video: no server needed (the scene test builds a real LIBERO env)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from foxglove.messages import CameraCalibration, CompressedImage, FrameTransforms, Log
from mcap.reader import make_reader

from sim_client import cli
from sim_client.recording.mcap_inspect import inspect_mcap
from sim_client.recording.mcap_log import (CALIBRATION_TOPICS, CAMERA_TOPICS, END_METADATA, EVENTS_TOPIC, LOG_TOPIC,
                                 PER_STEP_TOPICS, RESULT_TOPIC, TF_TOPIC, EpisodeInfo,
                                 EpisodeRecorder, MessageDecoder, decode_image)
from sim_client.recording.video import read_frames, write_video

REPO = Path(__file__).resolve().parents[1]


def _timing(step: int, version: str = "v1", **extra) -> dict:
    return {"backend": "local", "client_latency_ms": 1.0 + step, "server_latency_ms": None,
            "adapter_id": "spatial", "adapter_version": version, **extra}


def _decoded(path: Path) -> list[tuple]:
    """(schema, channel, message, decoded) for every message, CRCs checked."""
    decode, out = MessageDecoder(), []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            out.append((schema, channel, message, decode(schema, channel, message.data)))
    return out


def write_episode(path: Path, steps: int, image_format: str = "png") -> None:
    rng = np.random.default_rng(0)
    info = EpisodeInfo(suite="spatial", task_index=1, task_name="demo_task",
                       instruction="put the bowl on the plate", adapter_id="spatial",
                       adapter_version="v1", seed=3, init_index=41)
    with EpisodeRecorder(path, info, image_format=image_format) as rec:
        for step in range(steps):
            images = rng.integers(0, 255, (2, 128, 128, 3), dtype=np.uint8)
            rec.log_step(step, images, np.arange(9.0), np.full(7, 0.1), _timing(step))
        rec.finish({"success": True, "steps": steps, "seconds": 0.5, "status": "success",
                    "failure_reason": "", "latency_p50_ms": 1.0, "latency_p99_ms": 2.0})


@pytest.mark.parametrize("image_format", ["png", "jpeg"])
def test_recorded_episode_reads_back_with_official_schemas_and_wall_clock_times(tmp_path, image_format):
    path = tmp_path / "ep.mcap"
    before = time.time_ns()
    write_episode(path, 20, image_format)
    after = time.time_ns()
    counts: dict[str, int] = {}
    step_times: dict[str, list[int]] = {}
    official = {cls.get_schema().name: cls.get_schema() for cls in (CompressedImage, Log)}
    for schema, channel, message, msg in _decoded(path):
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        assert before <= message.log_time <= after  # wall-clock, not 1970
        if channel.topic in CAMERA_TOPICS or channel.topic == LOG_TOPIC:
            ref = official[schema.name]  # exactly the foxglove-sdk schema
            assert (schema.encoding, schema.data, channel.message_encoding) == (ref.encoding, bytes(ref.data),
                                                                                "protobuf")
            assert msg.timestamp.seconds * 10**9 + msg.timestamp.nanos == message.log_time
        if channel.topic in CAMERA_TOPICS:
            assert schema.name == "foxglove.CompressedImage" and msg.format == image_format
            assert msg.frame_id in ("agentview", "eye_in_hand") and decode_image(msg).shape == (128, 128, 3)
        if channel.topic in PER_STEP_TOPICS:
            step_times.setdefault(channel.topic, []).append(message.log_time)
        if channel.topic == "/action":
            assert msg["step"] == len(step_times["/action"]) - 1
    assert counts == {**{t: 20 for t in PER_STEP_TOPICS}, RESULT_TOPIC: 1, LOG_TOPIC: 3}
    times = list(step_times.values())
    assert all(t == times[0] for t in times) and times[0] == sorted(set(times[0]))  # one time per step
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary().statistics.message_count == 20 * len(PER_STEP_TOPICS) + 1 + 3
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    meta = metadata[END_METADATA]
    for key in ("suite", "task_index", "instruction", "adapter_id", "adapter_version",
                "base_fingerprint", "seed", "init_index", "success", "package_version"):
        assert key in meta
    assert meta["success"] == "true" and meta["init_index"] == "41"
    report = inspect_mcap(path)
    assert report.valid, report.errors
    assert report.images_checked == 40 and report.schema_validated


def test_log_lines_say_instruction_adapter_changes_and_result(tmp_path):
    path = tmp_path / "ep.mcap"
    info = EpisodeInfo(suite="spatial", task_index=0, task_name="t", instruction="put the bowl on the plate",
                       adapter_id="spatial")
    with EpisodeRecorder(path, info) as rec:
        for step, version in enumerate(["", "", "1", "2"]):
            extra = {"version_mismatch": True, "expected_adapter_version": "1"} if version == "2" else {}
            rec.log_step(step, np.zeros((2, 8, 8, 3), np.uint8), np.zeros(9), np.zeros(7),
                         _timing(step, version, **extra))
        rec.finish({"success": False, "steps": 4, "status": "policy_failure", "failure_reason": "too slow"})
    lines = [(msg.level.name if hasattr(msg.level, "name") else msg.level, msg.message, msg.name)
             for _, channel, _, msg in _decoded(path) if channel.topic == LOG_TOPIC]
    texts = [t for _, t, _ in lines]
    assert "instruction: put the bowl on the plate" in texts[0] and all(n == "tail-sim" for *_, n in lines)
    assert texts[1] == "step 0: answered by adapter spatial version -"
    assert texts[2] == "step 2: answered by adapter spatial version 1 (was spatial version -)"
    assert texts[3].startswith("step 3: answered by adapter spatial version 2") and "expected version 1" in texts[3]
    assert texts[4] == "result: failed (policy_failure) after 4 steps: too slow"
    assert len(lines) == 5 and inspect_mcap(path).valid


@pytest.mark.slow
def test_scene_transforms_and_calibrations_from_a_real_libero_env(tmp_path):
    from sim_client.env import TaskEnv
    from sim_client.suites import get_task

    env = TaskEnv(get_task("spatial", 0), cameras=False)
    try:
        env.reset(0)
        ee = env.low_dim()["ee_states"][:3]
        path = tmp_path / "scene.mcap"
        info = EpisodeInfo(suite="spatial", task_index=0, task_name="t", instruction="i", adapter_id="a")
        with EpisodeRecorder(path, info, scene=env) as rec:
            rec.log_step(0, np.zeros((2, 128, 128, 3), np.uint8), np.zeros(9), np.zeros(7), _timing(0))
            rec.finish({"success": False, "steps": 1, "status": "policy_failure", "failure_reason": "x"})
    finally:
        env.close()
    msgs = {channel.topic: (schema, msg) for schema, channel, _, msg in _decoded(path)}
    schema, tf = msgs[TF_TOPIC]
    assert schema.name == FrameTransforms.get_schema().name == "foxglove.FrameTransforms"
    edges = {(t.parent_frame_id, t.child_frame_id): t for t in tf.transforms}
    assert set(edges) == {("world", "robot0_base"), ("robot0_base", "end_effector"),
                          ("world", "agentview"), ("end_effector", "eye_in_hand")}
    base, hand = edges[("world", "robot0_base")], edges[("robot0_base", "end_effector")]

    def rot(q):  # quaternion (x, y, z, w) -> matrix
        x, y, z, w = q.x, q.y, q.z, q.w
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])

    vec = lambda v: np.array([v.x, v.y, v.z])  # noqa: E731
    world_ee = vec(base.translation) + rot(base.rotation) @ vec(hand.translation)
    np.testing.assert_allclose(world_ee, ee, atol=1e-6)  # composes to the env's end-effector position
    forward = rot(edges[("world", "agentview")].rotation) @ np.array([0.0, 0.0, 1.0])
    assert forward[0] < 0 and forward[2] < 0  # the agentview camera looks back and down at the table
    for topic, fovy in zip(CALIBRATION_TOPICS, (45.0, 75.0)):
        schema, cal = msgs[topic]
        assert schema.name == CameraCalibration.get_schema().name and (cal.width, cal.height) == (128, 128)
        assert cal.K[0] == pytest.approx(64 / math.tan(math.radians(fovy) / 2)) and cal.K[2] == 64
    report = inspect_mcap(path)
    assert report.valid, report.errors
    assert report.schemas[TF_TOPIC] == "foxglove.FrameTransforms"


def test_inspect_cli_reports_valid_and_detects_corruption(tmp_path, capsys):
    path = tmp_path / "ep.mcap"
    write_episode(path, 5)
    assert cli.main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "valid: yes" in out and "SUCCESS" in out
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # flip a byte inside a compressed chunk
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    assert cli.main(["inspect", str(bad)]) != 0
    err = capsys.readouterr()
    assert "valid: NO" in err.out or "invalid" in err.err
    data = bytearray(path.read_bytes())
    data[-80] ^= 0x01  # inside the summary section (statistics / indexes)
    bad.write_bytes(bytes(data))
    assert "summary CRC in the footer does not match" in " ".join(inspect_mcap(bad).errors)
    assert cli.main(["inspect", str(tmp_path / "missing.mcap")]) == 2


def test_inspect_flags_missing_steps(tmp_path):
    path = tmp_path / "short.mcap"
    info = EpisodeInfo(suite="spatial", task_index=0, task_name="t", instruction="i", adapter_id="a")
    with EpisodeRecorder(path, info) as rec:
        for step in range(4):
            rec.log_step(step, np.zeros((2, 8, 8, 3), np.uint8), np.zeros(9), np.zeros(7), _timing(step))
        rec.finish({"success": False, "steps": 6, "status": "policy_failure", "failure_reason": "x"})
    report = inspect_mcap(path)
    assert not report.valid
    assert any("4 messages for 6 steps" in e for e in report.errors)


def test_exception_inside_recorder_still_finishes_file(tmp_path):
    path = tmp_path / "ep.mcap"
    info = EpisodeInfo(suite="spatial", task_index=0, task_name="t", instruction="i", adapter_id="a")
    with pytest.raises(KeyboardInterrupt):
        with EpisodeRecorder(path, info) as rec:
            rec.log_step(0, np.zeros((2, 8, 8, 3), np.uint8), np.zeros(9), np.zeros(7), _timing(0))
            raise KeyboardInterrupt
    report = inspect_mcap(path)
    assert report.valid, report.errors
    assert report.result["status"] == "interrupted" and report.result["steps"] == 1


KILLED_WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from sim_client.recording.mcap_log import EpisodeInfo, EpisodeRecorder
    info = EpisodeInfo(suite="spatial", task_index=0, task_name="t", instruction="i", adapter_id="a")
    rec = EpisodeRecorder(sys.argv[1], info, flush_every=3)
    rng = np.random.default_rng(0)
    for step in range(10):
        rec.log_step(step, rng.integers(0, 255, (2, 64, 64, 3), dtype=np.uint8), np.zeros(9),
                     np.zeros(7), {"backend": "local", "client_latency_ms": 1.0,
                                    "adapter_id": "a", "adapter_version": None})
    print("ten steps logged", flush=True)
    time.sleep(60)
""")


def test_killed_writer_leaves_file_readable_up_to_last_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ten steps logged"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    # chunks are cut every 3 steps: steps 0-8 are on disk, step 9 died in memory
    report = inspect_mcap(path)
    assert report.truncated and not report.valid
    assert report.chunks == 3
    assert report.counts == {t: 9 for t in PER_STEP_TOPICS} | {RESULT_TOPIC: 0, EVENTS_TOPIC: 0, LOG_TOPIC: 2}
    assert report.images_checked == 18 and report.metadata["tail.episode_start"]["suite"] == "spatial"
    assert len(read_frames(path)) == 9
    assert cli.main(["inspect", str(path)]) == 1


def test_gif_side_by_side(tmp_path):
    path = tmp_path / "ep.mcap"
    write_episode(path, 6)
    out = tmp_path / "ep.gif"
    assert write_video(path, out, scale=1) == 6
    import imageio.v3 as iio

    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 6 and frames.shape[1:3] == (128, 256)
    assert cli.main(["video", str(path), "--out", str(tmp_path / "x.avi")]) == 2


def test_video_json_names_the_file_and_its_frames(tmp_path, capsys):
    path = tmp_path / "ep.mcap"
    write_episode(path, 2)
    assert cli.main(["video", str(path), "--out", str(tmp_path / "ep.gif"), "--scale", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == {
        "file": str(path), "video": str(tmp_path / "ep.gif"), "frames": 2}
    assert cli.main(["video", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "x.gif"), "--json"]) == 2
    assert "error" in json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_mp4_when_a_writer_is_installed(tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="mp4 needs imageio-ffmpeg (optional)")
    path = tmp_path / "ep.mcap"
    write_episode(path, 6)
    out = tmp_path / "ep.mp4"
    assert cli.main(["video", str(path), "--out", str(out)]) == 0
    import imageio.v2 as iio2

    with iio2.get_reader(out) as reader:
        frames = [f for f in reader]
    assert len(frames) == 6 and frames[0].shape == (256, 512, 3)


def test_inspect_flags_a_message_that_violates_its_schema(tmp_path):
    path = tmp_path / "bad_timing.mcap"
    info = EpisodeInfo(suite="spatial", task_index=0, task_name="t", instruction="i", adapter_id="a")
    with EpisodeRecorder(path, info) as rec:
        rec.log_step(0, np.zeros((2, 8, 8, 3), np.uint8), np.zeros(9), np.zeros(7),
                     {**_timing(0), "client_latency_ms": "fast"})
        rec.finish({"success": False, "steps": 1, "status": "policy_failure", "failure_reason": "x"})
    report = inspect_mcap(path)
    assert any(e.startswith("/policy/timing message 0: violates tail.PolicyTiming") for e in report.errors)


def test_committed_foxglove_layout_names_recorded_topics_and_fields():
    from sim_client.recording.mcap_log import FOXGLOVE_TOPICS, JSON_SCHEMAS

    doc = json.loads((REPO / "docs" / "foxglove_layout.json").read_text())
    panels = doc["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(panels)
    kinds = {p.split("!")[0] for p in panels}
    assert {"Image", "3D", "Plot", "RosOut"} <= kinds
    topics = set(FOXGLOVE_TOPICS) | set(JSON_SCHEMAS)
    for pid, cfg in panels.items():
        named = [cfg.get("topicToRender")] + list(cfg.get("topics", {}))
        named += [cfg.get("imageMode", {}).get(k) for k in ("imageTopic", "calibrationTopic")]
        for path in cfg.get("paths", []):
            topic, field_path = path["value"].split(".", 1)
            named.append(topic)
            fields = JSON_SCHEMAS[topic][1]["properties"]
            assert field_path.split("[")[0] in fields, (pid, path["value"])
        assert all(t in topics for t in named if t), (pid, named)
