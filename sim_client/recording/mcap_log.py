"""Per-episode MCAP recorder for Foxglove.

One file per episode, zstd chunks. The writer closes a chunk every `flush_every` steps and
flushes it to disk, so a client killed mid-episode leaves a file that a streaming reader
reads up to its last complete chunk (it only lacks the summary and footer).

Log times are wall-clock (UTC ns, steady within the file): every message of one step has
that step's time, and the step index is in each tail.* message. Foxglove topics use the
official schemas of the `foxglove-sdk` package (protobuf):
  /observation/images/agentview              foxglove.CompressedImage (PNG or JPEG)
  /observation/images/eye_in_hand            foxglove.CompressedImage
  /observation/images/<view>/calibration     foxglove.CameraCalibration (once, at step 0)
  /tf                                        foxglove.FrameTransforms (world, robot0_base,
                                             end_effector and both cameras, per step)
  /log                                       foxglove.Log (instruction, adapter changes, result)
and our own messages are JSON with a JSON schema:
  /observation/state                         tail.ObservationState
  /action                                    tail.Action
  /policy/timing                             tail.PolicyTiming
  /episode/result                            tail.EpisodeResult (one message, at the end)
  /episode/events                            tail.EpisodeEvents (one message, just before the
                                             result: target, destination, grasp and release
                                             positions from the simulator; sim_client.events)
/tf and the calibrations need the scene (`EpisodeRecorder(..., scene=task_env)`).
Metadata records: "tail.episode_start" when the file opens (so a killed file still says
what it was) and "tail.episode" when it is finished (the same fields plus the outcome).
`docs/foxglove_layout.json` is a Foxglove layout for these topics.
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from foxglove.messages import CameraCalibration, CompressedImage, FrameTransforms, Log, LogLevel
from mcap.writer import CompressionType, Writer
from PIL import Image

from toolbox.command_line import package_version
from sim_client.recording import mcap_scene

CAMERA_TOPICS = ("/observation/images/agentview", "/observation/images/eye_in_hand")
CAMERA_FRAMES = ("agentview", "eye_in_hand")
CALIBRATION_TOPICS = tuple(f"{t}/calibration" for t in CAMERA_TOPICS)
TF_TOPIC = "/tf"
LOG_TOPIC = "/log"
FOXGLOVE_TOPICS: dict[str, type] = {  # topic -> the foxglove-sdk message class it carries
    **{t: CompressedImage for t in CAMERA_TOPICS}, **{t: CameraCalibration for t in CALIBRATION_TOPICS},
    TF_TOPIC: FrameTransforms, LOG_TOPIC: Log}
LOG_NAME = "tail-sim"
STATE_TOPIC = "/observation/state"
ACTION_TOPIC = "/action"
TIMING_TOPIC = "/policy/timing"
RESULT_TOPIC = "/episode/result"
EVENTS_TOPIC = "/episode/events"
PER_STEP_TOPICS = (*CAMERA_TOPICS, STATE_TOPIC, ACTION_TOPIC, TIMING_TOPIC)
START_METADATA = "tail.episode_start"
END_METADATA = "tail.episode"
# robosuite / LIBERO run the controller at 20 Hz.
DEFAULT_CONTROL_PERIOD_NS = 50_000_000

_NUMBER_ARRAY = {"type": "array", "items": {"type": "number"}}
_NULLABLE_NUMBER = {"type": ["number", "null"]}
_POINT = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_NULLABLE_POINT = {"oneOf": [_POINT, {"type": "null"}]}


def _event(description: str, *extra: str) -> dict[str, Any]:
    props = {"step": {"type": "integer", "minimum": 0}, "hand": _POINT, "target": _POINT,
             **{k: _NULLABLE_POINT for k in extra}}
    return {"oneOf": [{"type": "object", "properties": props, "required": ["step", "hand", "target", *extra]},
                      {"type": "null"}], "description": description}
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
    EVENTS_TOPIC: ("tail.EpisodeEvents", {
        "title": "tail.EpisodeEvents",
        "description": "world-frame positions (m) from the simulator's state, read before the step's action",
        "type": "object",
        "properties": {
            "predicate": {"type": "array", "items": {"type": "string"},
                          "description": "the goal's first plan step, e.g. on akita_black_bowl_1 plate_1"},
            "kind": {"type": "string", "description": "place | articulate | switch"},
            "target": {"type": "string"},
            "destination": {"type": ["string", "null"]},
            "target_start": _POINT,
            "destination_start": _NULLABLE_POINT,
            "grasp": _event("first step commanding the gripper closed; null if it never closed"),
            "release": _event("first step after the grasp commanding it open; null if never", "destination"),
        },
        "required": ["predicate", "kind", "target", "destination", "target_start", "destination_start",
                     "grasp", "release"],
    }),
}


def foxglove_schema(message_class: type) -> tuple[str, str, bytes]:
    """(name, encoding, data) of a foxglove-sdk message class's official schema."""
    schema = message_class.get_schema()
    return schema.name, schema.encoding, bytes(schema.data)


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
    renderer: str = "stock"  # "fast" = sim_client.render.fast_render's simplified meshes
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


class MessageDecoder:
    """Decodes the messages of these files: JSON ones to dicts, Foxglove ones to protobuf
    objects built from the schema the file itself carries (mcap-protobuf-support)."""

    def __init__(self) -> None:
        from mcap_protobuf.decoder import DecoderFactory

        self._factory = DecoderFactory()
        self._decoders: dict[int, Any] = {}

    def __call__(self, schema: Any, channel: Any, data: bytes) -> Any:
        if channel.message_encoding == "json":
            return json.loads(data)
        if schema is None or schema.id not in self._decoders:
            decoder = self._factory.decoder_for(channel.message_encoding, schema) if schema else None
            if decoder is None:
                raise ValueError(f"{channel.topic}: no decoder for {channel.message_encoding!r} messages")
            self._decoders[schema.id] = decoder
        return self._decoders[schema.id](data)


def decode_image(msg: Any) -> np.ndarray:
    """A decoded foxglove.CompressedImage -> uint8 (H, W, 3)."""
    return np.asarray(Image.open(io.BytesIO(bytes(msg.data))).convert("RGB"))


def _floats(values: Any) -> list[float]:
    return [float(x) for x in np.asarray(values, dtype=np.float64).reshape(-1)]


class EpisodeRecorder:
    """Writes one episode. Use as a context manager: leaving the block (an exception or
    Ctrl-C included) finishes the file with a result, so it always gets its summary."""

    def __init__(self, path: str | Path, info: EpisodeInfo, image_format: str = "png",
                 flush_every: int = 1, scene: Any = None):
        """scene: the TaskEnv (or anything with `.sim`) whose poses and cameras go to /tf and
        the calibrations; None records without them."""
        if image_format not in ("png", "jpeg"):
            raise ValueError(f"image format must be png or jpeg, not {image_format!r}")
        self.path = Path(path)
        self.info = info
        self.image_format = image_format
        self.flush_every = max(1, int(flush_every))
        self.scene = scene
        self.steps_logged = 0
        self.finished = False
        self._wall0, self._mono0, self._last_ns = time.time_ns(), time.monotonic_ns(), 0
        self._answered: tuple | None = None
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
        schema_ids: dict[type, int] = {}
        for topic, cls in FOXGLOVE_TOPICS.items():
            if self.scene is None and cls in (CameraCalibration, FrameTransforms):
                continue
            if cls not in schema_ids:
                name, encoding, data = foxglove_schema(cls)
                schema_ids[cls] = self._writer.register_schema(name, encoding, data)
            channels[topic] = self._writer.register_channel(topic, "protobuf", schema_ids[cls])
        for topic, (name, schema) in JSON_SCHEMAS.items():
            schema_id = self._writer.register_schema(name, "jsonschema",
                                                     json.dumps(schema).encode())
            channels[topic] = self._writer.register_channel(topic, "json", schema_id)
        return channels

    def now_ns(self) -> int:
        """Wall-clock ns, steady within the file (from the monotonic clock), always increasing."""
        t = self._wall0 + time.monotonic_ns() - self._mono0
        self._last_ns = max(t, self._last_ns + 1)
        return self._last_ns

    def _add(self, topic: str, t_ns: int, message: dict[str, Any] | Any) -> None:
        data = (json.dumps(message, separators=(",", ":")).encode() if isinstance(message, dict)
                else message.encode())
        self._writer.add_message(self._channels[topic], log_time=t_ns, data=data,
                                 publish_time=t_ns)

    def log_line(self, t_ns: int, text: str, level: Any = LogLevel.Info) -> None:
        """One foxglove.Log line on /log."""
        self._add(LOG_TOPIC, t_ns, Log(timestamp=mcap_scene.stamp(t_ns), level=level, message=text,
                                       name=LOG_NAME, file="", line=0))

    def log_step(self, step: int, images: np.ndarray, state: np.ndarray, action: np.ndarray,
                 timing: dict[str, Any]) -> None:
        """One control step: the observation the action was computed from, the action and
        how long it took. images: uint8 (2, H, W, 3) = (agentview, eye_in_hand)."""
        if self.finished:
            raise RuntimeError("episode recorder already finished")
        t = self.now_ns()
        if self.steps_logged == 0:
            self._first_step(t, images)
        self._log_adapter_change(t, step, timing)
        for topic, frame, image in zip(CAMERA_TOPICS, CAMERA_FRAMES, images):
            self._add(topic, t, CompressedImage(timestamp=mcap_scene.stamp(t), frame_id=frame,
                                                data=encode_image(image, self.image_format),
                                                format=self.image_format))
        if self.scene is not None:
            self._add(TF_TOPIC, t, mcap_scene.transforms(self.scene.sim, t))
        state = _floats(state)
        self._add(STATE_TOPIC, t, {"step": step, "joint_states": state[:7],
                                   "gripper_states": state[7:9]})
        self._add(ACTION_TOPIC, t, {"step": step, "action": _floats(action)})
        self._add(TIMING_TOPIC, t, {"step": step, **timing})
        self.steps_logged += 1
        if self.steps_logged % self.flush_every == 0:
            self.flush()

    def _first_step(self, t: int, images: np.ndarray) -> None:
        info = self.info
        self.log_line(t, f"suite {info.suite} task {info.task_index} init {info.init_index}: "
                         f"instruction: {info.instruction}")
        if self.scene is not None:
            height, width = int(images.shape[1]), int(images.shape[2])
            for topic, frame in zip(CALIBRATION_TOPICS, CAMERA_FRAMES):
                self._add(topic, t, mcap_scene.calibration(self.scene.sim, frame, width, height, t))

    def _log_adapter_change(self, t: int, step: int, timing: dict[str, Any]) -> None:
        who = (timing.get("adapter_id"), timing.get("adapter_version"))
        if who == self._answered:
            return
        text = f"step {step}: answered by adapter {who[0]} version {who[1] or '-'}"
        if self._answered is not None:
            text += f" (was {self._answered[0]} version {self._answered[1] or '-'})"
        mismatch = bool(timing.get("version_mismatch"))
        if mismatch:
            text += f", expected version {timing.get('expected_adapter_version')}"
        self.log_line(t, text, LogLevel.Warning if mismatch else LogLevel.Info)
        self._answered = who

    def log_events(self, events: dict[str, Any]) -> None:
        """The episode's /episode/events message (sim_client.events.EventTracker.to_dict())."""
        if self.finished:
            raise RuntimeError("episode recorder already finished")
        self._add(EVENTS_TOPIC, self.now_ns(), events)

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
        t = self.now_ns()
        success = bool(result.get("success", False))
        reason = f": {result['failure_reason']}" if result.get("failure_reason") else ""
        self.log_line(t, f"result: {'success' if success else 'failed'} ({result.get('status', '')}) after "
                         f"{steps} steps{reason}", LogLevel.Info if success else LogLevel.Warning)
        self._add(RESULT_TOPIC, t, result)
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
