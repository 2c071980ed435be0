"""MCAP recorder, inspector and video: no server and no simulation needed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from sim_client import cli
from sim_client.mcap_inspect import inspect_mcap
from sim_client.mcap_log import (CAMERA_TOPICS, END_METADATA, PER_STEP_TOPICS, REQUIRED_TOPICS,
                                 RESULT_TOPIC, EpisodeInfo, EpisodeRecorder, compressed_image_schema)
from sim_client.video import read_frames, write_video

REPO = Path(__file__).resolve().parents[1]


def official_image_schema() -> dict:
    """Foxglove's published CompressedImage schema from shared/ (beside the repo, or the
    project's shared folder); the packaged copy must be the same document."""
    for candidate in (REPO / "shared", REPO.parent / "shared", Path("/work/shared")):
        path = candidate / "schemas" / "foxglove.CompressedImage.json"
        if path.is_file():
            official = json.loads(path.read_text())
            assert json.loads(compressed_image_schema()) == official
            return official
    return json.loads(compressed_image_schema())


def _timing(step: int) -> dict:
    return {"backend": "local", "client_latency_ms": 1.0 + step, "server_latency_ms": None,
            "adapter_id": "spatial", "adapter_version": "v1"}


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
def test_recorded_episode_reads_back_with_topics_counts_and_schema(tmp_path, image_format):
    path = tmp_path / "ep.mcap"
    write_episode(path, 20, image_format)
    validator = jsonschema.Draft7Validator(official_image_schema(),
                                           format_checker=jsonschema.FormatChecker())
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 20 * len(PER_STEP_TOPICS) + 1
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic in CAMERA_TOPICS:
                assert schema.name == "foxglove.CompressedImage"
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                msg = json.loads(message.data)
                validator.validate(msg)
                assert msg["format"] == image_format
                stamp = msg["timestamp"]
                assert stamp["sec"] * 10**9 + stamp["nsec"] == message.log_time
            else:  # log time is simulation time; /episode/result sits at the end
                step = json.loads(message.data).get("step", 20)
                assert message.log_time == step * 50_000_000
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert counts == {**{t: 20 for t in PER_STEP_TOPICS}, RESULT_TOPIC: 1}
    meta = metadata[END_METADATA]
    for key in ("suite", "task_index", "instruction", "adapter_id", "adapter_version",
                "base_fingerprint", "seed", "init_index", "success", "package_version"):
        assert key in meta
    assert meta["success"] == "true" and meta["init_index"] == "41"
    report = inspect_mcap(path)
    assert report.valid, report.errors
    assert report.images_checked == 40 and report.schema_validated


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
    from sim_client.mcap_log import EpisodeInfo, EpisodeRecorder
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
    assert report.counts == {t: 9 for t in PER_STEP_TOPICS} | {RESULT_TOPIC: 0}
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


def test_required_topics_constant_matches_recorder():
    assert set(REQUIRED_TOPICS) == set(PER_STEP_TOPICS) | {RESULT_TOPIC}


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
