"""Validate an episode MCAP file and summarise it (there is no `mcap doctor` in Python).

Checks, in order: magic and record framing, chunk CRCs and the data-section CRC (read
sequentially with mcap's StreamReader), the summary CRC in the footer, the summary's
statistics against the messages actually read, the required topics with their schema
names and encodings (Foxglove's official protobuf schemas, our JSON schemas), one message
per step on each per-step topic at the same wall-clock log time, and every message decoded
with the schema the file carries: JSON ones validated against it (jsonschema), Foxglove ones
parsed as protobuf, images also for a PNG/JPEG signature.

A file whose writer was killed has no summary or footer: it is reported as truncated
(invalid) but everything up to its last complete chunk is still read and summarised.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema, Statistics
from mcap.stream_reader import CRCValidationError, StreamReader

from sim_client.recording.mcap_log import (CAMERA_TOPICS, END_METADATA, EVENTS_TOPIC, FOXGLOVE_TOPICS, JSON_SCHEMAS,
                                           LOG_TOPIC, PER_STEP_TOPICS, RESULT_TOPIC, START_METADATA, MessageDecoder,
                                           foxglove_schema)

_IMAGE_MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}
_FOOTER_BODY = 8 + 8 + 4  # summary_start, summary_offset_start, summary_crc
_YEAR_2001_NS = 978_307_200 * 10**9  # log times before this are not wall-clock times
_TRUNCATED = "truncated"


@dataclass
class McapReport:
    path: str
    errors: list[str] = field(default_factory=list)
    truncated: bool = False
    chunks: int = 0
    counts: dict[str, int] = field(default_factory=dict)   # topic -> messages read
    schemas: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    result: dict[str, Any] | None = None
    events: dict[str, Any] | None = None  # /episode/events (sim_client.events), if recorded
    images_checked: int = 0
    schema_validated: bool = False  # messages checked against their registered JSON schemas
    encodings: dict[str, str] = field(default_factory=dict)  # topic -> message encoding

    @property
    def valid(self) -> bool:
        return not self.errors

    @property
    def steps(self) -> int:
        """Complete steps read: the fewest messages on any per-step topic."""
        return min((self.counts.get(t, 0) for t in PER_STEP_TOPICS), default=0)

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "valid": self.valid, "steps": self.steps}


class _Reading:
    """Accumulates what the record stream says."""

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.counts: Counter[int] = Counter()
        self.times: dict[int, list[int]] = defaultdict(list)
        self.messages: dict[int, list[bytes]] = defaultdict(list)
        self.metadata: dict[str, dict[str, str]] = {}
        self.metadata_count = 0
        self.statistics: Statistics | None = None
        self.footer: Footer | None = None
        self.saw_data_end = False
        self.chunks = 0


def _read_records(path: Path, report: McapReport) -> _Reading:
    reading = _Reading()
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True)
        try:
            for record in reader.records:
                _take(record, reading)
        except EndOfFile:
            report.truncated = True
            report.errors.append(_TRUNCATED)  # completed by inspect_mcap with what is readable
        except CRCValidationError as e:
            report.errors.append(f"CRC check failed: {e}")
        except (McapError, ValueError, struct.error) as e:
            report.errors.append(f"unreadable MCAP record stream: {e}")
    return reading


def _take(record: Any, reading: _Reading) -> None:
    if isinstance(record, Schema):
        reading.schemas[record.id] = record
    elif isinstance(record, Channel):
        reading.channels[record.id] = record
    elif isinstance(record, Message):
        reading.counts[record.channel_id] += 1
        reading.times[record.channel_id].append(record.log_time)
        reading.messages[record.channel_id].append(record.data)
    elif isinstance(record, Metadata):
        reading.metadata[record.name] = dict(record.metadata)
        reading.metadata_count += 1
    elif isinstance(record, Statistics):
        reading.statistics = record
    elif isinstance(record, DataEnd):
        reading.saw_data_end = True
    elif isinstance(record, Footer):
        reading.footer = record


def _check_summary_crc(path: Path, footer: Footer, report: McapReport) -> None:
    if footer.summary_crc == 0 or footer.summary_start == 0:
        return
    data = path.read_bytes()
    footer_start = len(data) - 8 - (1 + 8 + _FOOTER_BODY)
    covered = data[footer.summary_start: footer_start + 1 + 8 + 8 + 8]
    if zlib.crc32(covered) != footer.summary_crc:
        report.errors.append("summary CRC in the footer does not match the summary section")


def _count_chunks(path: Path) -> int:
    with open(path, "rb") as f:
        n = 0
        try:
            for record in StreamReader(f, emit_chunks=True).records:
                n += isinstance(record, Chunk)
        except (McapError, ValueError, struct.error):
            pass
        return n


def _check_statistics(reading: _Reading, report: McapReport) -> None:
    stats = reading.statistics
    if stats is None:
        if not report.truncated:
            report.errors.append("no statistics record in the summary")
        return
    total = sum(reading.counts.values())
    if stats.message_count != total:
        report.errors.append(f"statistics say {stats.message_count} messages, read {total}")
    for channel_id, n in stats.channel_message_counts.items():
        if reading.counts.get(channel_id, 0) != n:
            topic = reading.channels[channel_id].topic if channel_id in reading.channels else channel_id
            report.errors.append(f"statistics say {n} messages on {topic}, "
                                 f"read {reading.counts.get(channel_id, 0)}")
    if stats.chunk_count != report.chunks:
        report.errors.append(f"statistics say {stats.chunk_count} chunks, read {report.chunks}")
    for what, expected, actual in (("channels", stats.channel_count, len(reading.channels)),
                                   ("schemas", stats.schema_count, len(reading.schemas)),
                                   ("metadata records", stats.metadata_count, reading.metadata_count)):
        if expected != actual:
            report.errors.append(f"statistics say {expected} {what}, read {actual}")
    all_times = [t for ts in reading.times.values() for t in ts]
    if all_times and (stats.message_start_time != min(all_times)
                      or stats.message_end_time != max(all_times)):
        report.errors.append("statistics message time range differs from the messages read")


def _check_topics(reading: _Reading, report: McapReport) -> dict[str, int]:
    by_topic = {c.topic: cid for cid, c in reading.channels.items()}
    expected = {t: (foxglove_schema(cls)[0], "protobuf", "protobuf") for t, cls in FOXGLOVE_TOPICS.items()}
    expected.update({t: (name, "jsonschema", "json") for t, (name, _) in JSON_SCHEMAS.items()})
    # /tf and calibrations need a scene; files written before /episode/events existed lack it
    required = {*CAMERA_TOPICS, LOG_TOPIC, *JSON_SCHEMAS} - {EVENTS_TOPIC}
    for topic, (schema_name, schema_encoding, message_encoding) in expected.items():
        if topic not in by_topic:
            if topic in required:
                report.errors.append(f"required topic {topic} is missing")
            continue
        channel = reading.channels[by_topic[topic]]
        schema = reading.schemas.get(channel.schema_id)
        name = schema.name if schema else "<none>"
        report.schemas[topic] = name
        report.encodings[topic] = channel.message_encoding
        if name != schema_name:
            report.errors.append(f"{topic} has schema {name!r}, expected {schema_name!r}")
        if schema and schema.encoding != schema_encoding:
            report.errors.append(f"{topic} schema encoding is {schema.encoding!r}, expected {schema_encoding!r}")
        if channel.message_encoding != message_encoding:
            report.errors.append(f"{topic} message encoding is {channel.message_encoding!r}, "
                                 f"expected {message_encoding!r}")
    report.counts = {c.topic: reading.counts.get(cid, 0) for cid, c in reading.channels.items()}
    return by_topic


def _check_steps(reading: _Reading, by_topic: dict[str, int], report: McapReport) -> None:
    if RESULT_TOPIC in by_topic:
        results = reading.messages.get(by_topic[RESULT_TOPIC], [])
        if len(results) == 1:
            report.result = json.loads(results[0])
        elif not report.truncated:
            report.errors.append(f"{RESULT_TOPIC} has {len(results)} messages, expected 1")
    events = reading.messages.get(by_topic[EVENTS_TOPIC], []) if EVENTS_TOPIC in by_topic else []
    if len(events) > 1:
        report.errors.append(f"{EVENTS_TOPIC} has {len(events)} messages, expected at most 1")
    elif events:
        report.events = json.loads(events[0])
    steps = int(report.result["steps"]) if report.result else None
    step_times = None
    for topic in PER_STEP_TOPICS:
        if topic not in by_topic:
            continue
        times = reading.times.get(by_topic[topic], [])
        if steps is not None and len(times) != steps:
            report.errors.append(f"{topic} has {len(times)} messages for {steps} steps")
        if any(b <= a for a, b in zip(times, times[1:])):
            report.errors.append(f"{topic} log times do not increase step by step")
        if times and times[0] < _YEAR_2001_NS:
            report.errors.append(f"{topic} log times are not wall-clock times (first is {times[0]} ns)")
        n = min(len(times), len(step_times)) if step_times is not None else 0
        if step_times is not None and times[:n] != step_times[:n]:
            report.errors.append(f"{topic} log times differ from the other per-step topics'")
        step_times = times if step_times is None else step_times


def _check_messages(reading: _Reading, by_topic: dict[str, int], report: McapReport) -> None:
    """Every message decoded with the schema the file carries: JSON ones validated against
    it (when jsonschema is installed), protobuf ones parsed; images also for a PNG/JPEG
    signature."""
    try:
        import jsonschema
    except ImportError:
        jsonschema = None
    decode = MessageDecoder()
    for topic, channel_id in sorted(by_topic.items()):
        channel = reading.channels[channel_id]
        schema = reading.schemas.get(channel.schema_id)
        validator = None
        if jsonschema is not None and schema is not None and schema.encoding == "jsonschema":
            validator = jsonschema.Draft7Validator(json.loads(schema.data))
            report.schema_validated = True
        is_image = topic in CAMERA_TOPICS
        for i, data in enumerate(reading.messages.get(channel_id, [])):
            problem = _message_problem(decode, schema, channel, data, validator, is_image)
            if problem:
                report.errors.append(f"{topic} message {i}: {problem}")
                break
            report.images_checked += is_image


def _message_problem(decode: MessageDecoder, schema: Any, channel: Any, data: bytes, validator: Any,
                     is_image: bool) -> str:
    try:
        msg = decode(schema, channel, data)
    except Exception as e:  # noqa: BLE001 (JSON, protobuf or missing-decoder errors alike)
        return f"cannot decode as {channel.message_encoding} ({type(e).__name__}: {e})"
    if validator is not None:
        errors = sorted(validator.iter_errors(msg), key=lambda e: list(e.path))
        if errors:
            return f"violates {schema.name}: {errors[0].message}"
    if not is_image:
        return ""
    if not msg.frame_id:
        return "image has no frame_id"
    magic = _IMAGE_MAGIC.get(msg.format)
    if magic is None:
        return f"format {msg.format!r} is not png or jpeg"
    if not bytes(msg.data).startswith(magic):
        return f"data does not start with the {msg.format} signature"
    return ""


def inspect_mcap(path: str | Path) -> McapReport:
    path = Path(path)
    report = McapReport(path=str(path))
    if not path.is_file():
        report.errors.append(f"no such file: {path}")
        return report
    reading = _read_records(path, report)
    if not reading.channels and report.errors:
        return report
    report.chunks = _count_chunks(path)
    report.metadata = reading.metadata
    if reading.footer is not None:
        _check_summary_crc(path, reading.footer, report)
    _check_statistics(reading, report)
    by_topic = _check_topics(reading, report)
    _check_steps(reading, by_topic, report)
    _check_messages(reading, by_topic, report)
    if report.truncated:
        report.errors[report.errors.index(_TRUNCATED)] = (
            f"truncated: no summary or footer (was the writer killed?); {report.chunks} complete chunk(s) "
            f"with {sum(report.counts.values())} messages and {report.steps} complete steps are readable; "
            f"`tail-sim recover {path.name}` rewrites them into a valid indexed file")
    if not report.truncated and END_METADATA not in reading.metadata:
        report.errors.append(f"metadata record {END_METADATA!r} is missing")
    return report


def format_events(events: dict[str, Any]) -> list[str]:
    """The /episode/events message in a few lines."""
    def xyz(p):
        return "-" if p is None else "(" + ", ".join(f"{v:.3f}" for v in p) + ")"

    e = events
    where = f", destination {e['destination']} at {xyz(e.get('destination_start'))}" if e.get("destination") else ""
    lines = [f"events ({' '.join(e.get('predicate') or [])}): target {e.get('target')} starts at "
             f"{xyz(e.get('target_start'))}{where}"]
    for name in ("grasp", "release"):
        ev = e.get(name)
        if ev is None:
            lines.append(f"  {name}: none")
            continue
        where = f", destination at {xyz(ev.get('destination'))}" if ev.get("destination") else ""
        lines.append(f"  {name} at step {ev['step']}: hand {xyz(ev['hand'])}, target {xyz(ev['target'])}{where}")
    return lines


def format_report(report: McapReport) -> str:
    meta = report.metadata.get(END_METADATA) or report.metadata.get(START_METADATA) or {}
    lines = [f"file: {report.path}"]
    if meta:
        lines.append(f"suite {meta.get('suite')} task {meta.get('task_index')} "
                     f"({meta.get('task_name')}), init state {meta.get('init_index')}, "
                     f"seed {meta.get('seed')}")
        lines.append(f"instruction: {meta.get('instruction')}")
        lines.append(f"adapter {meta.get('adapter_id')} version {meta.get('adapter_version') or '-'}"
                     f", base {meta.get('base_fingerprint', '')[:16] or '-'}"
                     f", backend {meta.get('backend')}, tail {meta.get('package_version')}")
    r = report.result
    if r:
        p50, p99 = r.get("latency_p50_ms"), r.get("latency_p99_ms")
        lat = f"{p50:.2f}/{p99:.2f} ms" if p50 is not None and p99 is not None else "-"
        lines.append(f"result: {'SUCCESS' if r.get('success') else 'FAILED'} ({r.get('status')}) "
                     f"after {r.get('steps')} steps, {float(r.get('seconds') or 0):.1f} s, "
                     f"action latency p50/p99 {lat}")
        if r.get("answered_by"):
            lines.append(f"answered by: {', '.join(r['answered_by'])}")
        if r.get("failure_reason"):
            lines.append(f"failure reason: {r['failure_reason']}")
    else:
        lines.append(f"result: none ({report.steps} complete steps readable)")
    if report.events:
        lines.extend(format_events(report.events))
    lines.append(f"chunks: {report.chunks}, images checked: {report.images_checked}"
                 f"{', every message decoded with its schema' if report.schema_validated else ''}")
    for topic, n in sorted(report.counts.items()):
        lines.append(f"  {topic:44s} {n:5d}  {report.schemas.get(topic, ''):28s} {report.encodings.get(topic, '')}")
    if report.valid:
        lines.append("valid: yes")
    else:
        lines.append("valid: NO")
        lines.extend(f"  - {e}" for e in report.errors)
    return "\n".join(lines)
