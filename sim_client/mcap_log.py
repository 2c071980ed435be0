"""Per-episode MCAP recorder for Foxglove.

One file per episode, zstd chunks. The writer closes a chunk every `flush_every` steps and
flushes it to disk, so a client killed mid-episode leaves a file that a streaming reader
reads up to its last complete chunk (it only lacks the summary and footer).

Topics (log time = simulation time = step index x control period):
  /observation/images/agentview    foxglove.CompressedImage (jsonschema / json, base64 PNG or JPEG)
  /observation/images/eye_in_hand  foxglove.CompressedImage
  /observation/state               tail.ObservationState
  /action                          tail.Action
  /policy/timing                   tail.PolicyTiming
  /episode/result                  tail.EpisodeResult (one message, at the end)
Metadata records: "tail.episode_start" when the file opens (so a killed file still says
what it was) and "tail.episode" when it is finished (the same fields plus the outcome).
"""

from __future__ import annotations

import base64
import io
import json
from dataclasses import asdict, dataclass, field
from importlib import resources
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer
from PIL import Image

IMAGE_SCHEMA_NAME = "foxglove.CompressedImage"
CAMERA_TOPICS = ("/observation/images/agentview", "/observation/images/eye_in_hand")
CAMERA_FRAMES = ("agentview", "eye_in_hand")
STATE_TOPIC = "/observation/state"
ACTION_TOPIC = "/action"
TIMING_TOPIC = "/policy/timing"
RESULT_TOPIC = "/episode/result"
PER_STEP_TOPICS = (*CAMERA_TOPICS, STATE_TOPIC, ACTION_TOPIC, TIMING_TOPIC)
REQUIRED_TOPICS = (*PER_STEP_TOPICS, RESULT_TOPIC)
START_METADATA = "tail.episode_start"
END_METADATA = "tail.episode"
# robosuite / LIBERO run the controller at 20 Hz.
DEFAULT_CONTROL_PERIOD_NS = 50_000_000

_NUMBER_ARRAY = {"type": "array", "items": {"type": "number"}}
_NULLABLE_NUMBER = {"type": ["number", "null"]}
JSON_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    STATE_TOPIC: ("tail.ObservationState", {
        "title": "tail.ObservationState",
        "type": "object",
        "properties": {
            "step": {"type": "integer", "minimum": 0},
            "joint_states": {**_NUMBER_ARRAY, "minItems": 7, "maxItems": 7},
            "gripper_states": {**_NUMBER_ARRAY, "minItems": 2, "maxItems": 2},
        },
        "required": ["step", "joint_states", "gripper_states"],
    }),
    ACTION_TOPIC: ("tail.Action", {
        "title": "tail.Action",
        "description": "7-D OSC_POSE delta (dx, dy, dz, droll, dpitch, dyaw) and gripper (-1 open, +1 close)",
        "type": "object",
        "properties": {
            "step": {"type": "integer", "minimum": 0},
            "action": {**_NUMBER_ARRAY, "minItems": 7, "maxItems": 7},
        },
        "required": ["step", "action"],
    }),
    TIMING_TOPIC: ("tail.PolicyTiming", {
        "title": "tail.PolicyTiming",
        "type": "object",
        "properties": {
            "step": {"type": "integer", "minimum": 0},
            "backend": {"type": "string"},
            "client_latency_ms": {"type": "number"},
            "server_latency_ms": _NULLABLE_NUMBER,
            "adapter_id": {"type": "string"},
            "adapter_version": {"type": ["string", "null"]},
            "expected_adapter_version": {"type": ["string", "null"]},
            "version_mismatch": {"type": "boolean"},
            "retries": {"type": "integer", "minimum": 0},
            "server_replica_id": {"type": "string"},
            "server_queue_ms": {"type": "number"},
            "server_compute_ms": {"type": "number"},
            "server_batch_size": {"type": "integer"},
        },
        "required": ["step", "backend", "client_latency_ms", "adapter_id", "adapter_version"],
    }),
    RESULT_TOPIC: ("tail.EpisodeResult", {
        "title": "tail.EpisodeResult",
        "type": "object",
        "properties": {
            "success": {"type": "boolean"},
            "steps": {"type": "integer", "minimum": 0},
            "seconds": {"type": "number"},
            "status": {"type": "string", "description": "success | policy_failure | server_gone | interrupted | error"},
            "failure_reason": {"type": "string"},
            "latency_p50_ms": _NULLABLE_NUMBER,
            "latency_p99_ms": _NULLABLE_NUMBER,
            "adapter_version": {"type": ["string", "null"]},
            "version_mismatches": {"type": "integer", "minimum": 0},
            "retries": {"type": "integer", "minimum": 0},
            "answered_by": {"type": "array", "items": {"type": "string"},
                            "description": "adapter id and version, in the order they first answered"},
        },
        "required": ["success", "steps", "status", "failure_reason"],
    }),
}


def package_version() -> str:
    try:
        return version("tail-robot")
    except PackageNotFoundError:
        return "0+unknown"


def compressed_image_schema() -> bytes:
    """Foxglove's published CompressedImage JSON schema, shipped with the package."""
    return (resources.files("sim_client") / "schemas" / "foxglove.CompressedImage.json").read_bytes()


@dataclass
class EpisodeInfo:
    """What the episode is; written as MCAP metadata (all values become strings)."""
    suite: str
    task_index: int
    task_name: str
    instruction: str
    adapter_id: str
    adapter_version: str = ""
    base_fingerprint: str = ""
    seed: int = 0
    init_index: int = 0
    backend: str = "remote"
    session_id: str = ""
    renderer: str = "stock"  # "fast" = sim_client.fast_render's simplified meshes
    control_period_ns: int = DEFAULT_CONTROL_PERIOD_NS
    package_version: str = field(default_factory=package_version)

    def as_metadata(self) -> dict[str, str]:
        return {k: str(v) for k, v in asdict(self).items()}


def encode_image(image: np.ndarray, fmt: str = "png", jpeg_quality: int = 90) -> bytes:
    """uint8 (H, W, 3) -> PNG or JPEG bytes."""
    buf = io.BytesIO()
    pil = Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8))
    if fmt == "png":
        pil.save(buf, format="PNG", compress_level=1)  # speed over size: zstd runs on top
    elif fmt == "jpeg":
        pil.save(buf, format="JPEG", quality=jpeg_quality)
    else:
        raise ValueError(f"image format must be png or jpeg, not {fmt!r}")
    return buf.getvalue()


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _floats(values: Any) -> list[float]:
    return [float(x) for x in np.asarray(values, dtype=np.float64).reshape(-1)]


class EpisodeRecorder:
    """Writes one episode. Use as a context manager: leaving the block (an exception or
    Ctrl-C included) finishes the file with a result, so it always gets its summary."""

    def __init__(self, path: str | Path, info: EpisodeInfo, image_format: str = "png",
                 flush_every: int = 1):
        if image_format not in ("png", "jpeg"):
            raise ValueError(f"image format must be png or jpeg, not {image_format!r}")
        self.path = Path(path)
        self.info = info
        self.image_format = image_format
        self.flush_every = max(1, int(flush_every))
        self.steps_logged = 0
        self.finished = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        # chunk_size is large on purpose: chunks are cut by flush(), every flush_every steps.
        self._writer = Writer(self._file, chunk_size=64 * 1024 * 1024,
                              compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._writer.start(profile="", library=f"tail-sim {info.package_version}")
        self._channels = self._register_channels()
        self._writer.add_metadata(START_METADATA, info.as_metadata())
        self._writer.flush()
        self._file.flush()

    def _register_channels(self) -> dict[str, int]:
        channels: dict[str, int] = {}
        image_schema = self._writer.register_schema(IMAGE_SCHEMA_NAME, "jsonschema",
                                                    compressed_image_schema())
        for topic in CAMERA_TOPICS:
            channels[topic] = self._writer.register_channel(topic, "json", image_schema)
        for topic, (name, schema) in JSON_SCHEMAS.items():
            schema_id = self._writer.register_schema(name, "jsonschema",
                                                     json.dumps(schema).encode())
            channels[topic] = self._writer.register_channel(topic, "json", schema_id)
        return channels

    def time_ns(self, step: int) -> int:
        return int(step) * int(self.info.control_period_ns)

    def _add(self, topic: str, t_ns: int, message: dict[str, Any]) -> None:
        data = json.dumps(message, separators=(",", ":")).encode()
        self._writer.add_message(self._channels[topic], log_time=t_ns, data=data,
                                 publish_time=t_ns)

    def log_step(self, step: int, images: np.ndarray, state: np.ndarray, action: np.ndarray,
                 timing: dict[str, Any]) -> None:
        """One control step: the observation the action was computed from, the action and
        how long it took. images: uint8 (2, H, W, 3) = (agentview, eye_in_hand)."""
        if self.finished:
            raise RuntimeError("episode recorder already finished")
        t = self.time_ns(step)
        for topic, frame, image in zip(CAMERA_TOPICS, CAMERA_FRAMES, images):
            self._add(topic, t, {
                "timestamp": _stamp(t),
                "frame_id": frame,
                "data": base64.b64encode(encode_image(image, self.image_format)).decode("ascii"),
                "format": self.image_format,
            })
        state = _floats(state)
        self._add(STATE_TOPIC, t, {"step": step, "joint_states": state[:7],
                                   "gripper_states": state[7:9]})
        self._add(ACTION_TOPIC, t, {"step": step, "action": _floats(action)})
        self._add(TIMING_TOPIC, t, {"step": step, **timing})
        self.steps_logged += 1
        if self.steps_logged % self.flush_every == 0:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to the OS, so a kill loses at most this chunk."""
        self._writer.flush()
        self._file.flush()

    def finish(self, result: dict[str, Any]) -> None:
        """Write /episode/result, the final metadata record, summary and footer."""
        if self.finished:
            return
        self.finished = True
        steps = int(result.get("steps", self.steps_logged))
        self._add(RESULT_TOPIC, self.time_ns(steps), result)
        meta = self.info.as_metadata()
        meta.update({
            "success": str(bool(result.get("success", False))).lower(),
            "steps": str(steps),
            "status": str(result.get("status", "")),
            "failure_reason": str(result.get("failure_reason", "")),
        })
        self._writer.add_metadata(END_METADATA, meta)
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> "EpisodeRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.finished:
            return
        if exc_type is KeyboardInterrupt:
            status, reason = "interrupted", "interrupted (Ctrl-C)"
        elif exc_type is not None:
            status, reason = "error", f"{exc_type.__name__}: {exc}"
        else:
            status, reason = "error", "recorder closed without a result"
        self.finish({"success": False, "steps": self.steps_logged, "status": status,
                     "failure_reason": reason, "seconds": 0.0,
                     "latency_p50_ms": None, "latency_p99_ms": None})
