"""Wire schema between `tail-serve` and its clients (imports only numpy and the standard library).

No pickle. ``act_request`` and ``act_reply`` carry arrays and are binary byte strings
(Zenoh encoding ``application/octet-stream``, ENCODING_BINARY):

    offset  size  field
    0       4     magic b"TAIL"
    4       2     protocol version, little-endian uint16 (PROTOCOL_VERSION = 1)
    6       4     header length N, little-endian uint32 (N <= MAX_HEADER_BYTES)
    10      N     header: UTF-8 JSON object
    10+N    ...   array bytes, concatenated in the order of header["arrays"]

The header is ``{"type": T, "fields": {...}, "arrays": [{"name", "dtype", "shape"}, ...]}``.
Array dtypes are explicit little-endian numpy strings from a whitelist (``|u1``, ``<f4``);
each array's byte length must equal prod(shape) * itemsize, and the array section must be
consumed exactly. A whole message is at most MAX_MESSAGE_BYTES (4 MiB). Before anything is
parsed or allocated the decoder bounds the header (MAX_HEADER_BYTES), its JSON nesting
(MAX_JSON_DEPTH) and integers (MAX_INT_DIGITS), and every array dimension and byte count
(by what the payload holds); any other failure while decoding is a ProtocolError too, so a
receiver that catches ProtocolError has caught everything a hostile peer can send.

``error`` and ``info`` carry no arrays and are plain UTF-8 JSON, ``{"type": T, "fields": {...}}``
(Zenoh encoding ``application/json``, ENCODING_JSON), so generic Zenoh tools (``z_get``,
``z_sub``) and any language's JSON parser read health, adapter listings, events and errors.
The decoder tells the two forms apart by the first byte (``{`` or ``T``).

Message types:

- ``act_request`` (client -> ``<ns>/act`` or ``<ns>/replica/<id>/act``)
    fields: adapter_id str, session_id str, step int >= 0, reset bool, instruction str,
            client_time_ns int (sender's wall clock, echoed back)
    arrays: images uint8 (2, H, W, 3), views (agentview, eye_in_hand), RGB, right side up;
            state float32 (9,) = joint_states(7) + gripper_states(2); all finite
- ``act_reply``
    fields: adapter_id, adapter_version int, session_id, step, client_time_ns (echoed),
            server_ms (receive -> reply), queue_ms, compute_ms, batch_size, replica_id
    arrays: action float32 (7,)
- ``error``
    fields: code (one of ERROR_CODES), message (one line), session_id, step (when known),
            retry_after_ms int >= 0 (adapter_loading only: when asking again should find it loaded)
- ``info`` (replies of ``<ns>/adapters`` and ``<ns>/health``, and ``<ns>/events`` samples)
    fields: any JSON object; no arrays

Key expressions (namespace ``tail`` by default), see ``Keys``:
``<ns>/act``, ``<ns>/adapters``, ``<ns>/health``, ``<ns>/events``, ``<ns>/alive/<replica>``,
and per replica ``<ns>/replica/<replica>/{act,adapters,health}``. Several replicas on the
same key would each compute every request, so clients pick one live replica (liveliness
tokens under ``<ns>/alive/``) and send to its own key.
"""
from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MAGIC = b"TAIL"
PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 4 * 1024 * 1024
MAX_HEADER_BYTES = 64 * 1024
MAX_STRING_CHARS = 2048
MAX_JSON_DEPTH = 16
MAX_INT_DIGITS = 24                    # int64 and nanosecond clocks fit; a 4,300-digit int does not
MAX_IMAGE_SIDE = 512
N_VIEWS = 2
STATE_DIM = 9
ACTION_DIM = 7
_PREFIX = struct.Struct("<4sHI")
ENCODING_BINARY = "application/octet-stream"  # act_request, act_reply
ENCODING_JSON = "application/json"            # error, info
_JSON_TYPES = ("error", "info")
_DTYPES = {"|u1": np.uint8, "<f4": np.float32}

ERROR_CODES = (
    "bad_request",      # undecodable or invalid message
    "unknown_adapter",  # no such adapter id in the store
    "adapter_invalid",  # the adapter exists but its file cannot be served
    "bad_step",         # out-of-order or repeated step for the session
    "non_finite_action",  # the policy produced NaN or inf for this observation (never sent as an action)
    "overloaded",       # queue full, or too many requests waiting for adapter loads
    "adapter_loading",  # its adapter's tensors are not loaded yet, the wait's bound passed; retry after retry_after_ms
    "shutting_down",    # server is draining
    "internal",         # a bug on the server side; message says what
)


class ProtocolError(ValueError):
    """A message that cannot be encoded or decoded; str(err) is one line saying why."""


@dataclass
class ActRequest:
    adapter_id: str
    session_id: str
    step: int
    images: np.ndarray                 # uint8 (2, H, W, 3)
    state: np.ndarray                  # float32 (9,)
    instruction: str = ""
    reset: bool = False
    client_time_ns: int = 0


@dataclass
class ActReply:
    action: np.ndarray                 # float32 (7,)
    adapter_id: str
    adapter_version: int
    session_id: str = ""
    step: int = 0
    client_time_ns: int = 0
    server_ms: float = 0.0
    queue_ms: float = 0.0
    compute_ms: float = 0.0
    batch_size: int = 1
    replica_id: str = ""


@dataclass
class ErrorReply:
    code: str
    message: str
    session_id: str = ""
    step: int = -1
    retry_after_ms: int | None = None  # adapter_loading: ask again after this long (absent: not said)


@dataclass
class Info:
    data: dict[str, Any] = field(default_factory=dict)


Message = ActRequest | ActReply | ErrorReply | Info


class Keys:
    """Key expressions of one namespace."""

    def __init__(self, namespace: str = "tail"):
        namespace = namespace.strip("/")
        if not namespace or any(c in namespace for c in "*$?#"):
            raise ProtocolError(f"bad namespace {namespace!r}: use plain key chunks like 'tail' or 'lab/robot1'")
        self.ns = namespace
        self.act = f"{namespace}/act"
        self.adapters = f"{namespace}/adapters"
        self.health = f"{namespace}/health"
        self.metrics = f"{namespace}/metrics"
        self.events = f"{namespace}/events"
        self.alive_prefix = f"{namespace}/alive"
        self.alive_any = f"{namespace}/alive/*"

    def alive(self, replica_id: str) -> str:
        return f"{self.alive_prefix}/{replica_id}"

    def replica(self, replica_id: str, endpoint: str) -> str:
        """Per-replica key, endpoint in {"act", "adapters", "health", "metrics"}."""
        return f"{self.ns}/replica/{replica_id}/{endpoint}"

    def replica_from_alive(self, key: str) -> str:
        return key[len(self.alive_prefix) + 1:]


# ---------------------------------------------------------------- encoding

def _pack(msg_type: str, fields: dict[str, Any], arrays: list[tuple[str, np.ndarray]]) -> bytes:
    specs, blobs = [], []
    for name, arr in arrays:
        arr = np.ascontiguousarray(arr)
        dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        if dtype.str not in _DTYPES:
            raise ProtocolError(f"array {name!r}: dtype {arr.dtype} not allowed (use uint8 or float32)")
        arr = arr.astype(dtype.newbyteorder("<"), copy=False)
        specs.append({"name": name, "dtype": arr.dtype.str, "shape": list(arr.shape)})
        blobs.append(arr.tobytes())
    header = json.dumps({"type": msg_type, "fields": fields, "arrays": specs},
                        separators=(",", ":"), allow_nan=False).encode("utf-8")
    if len(header) > MAX_HEADER_BYTES:
        raise ProtocolError(f"header of {len(header)} bytes exceeds {MAX_HEADER_BYTES}")
    out = b"".join([_PREFIX.pack(MAGIC, PROTOCOL_VERSION, len(header)), header, *blobs])
    if len(out) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {len(out)} bytes exceeds {MAX_MESSAGE_BYTES}")
    return out


def _pack_json(msg_type: str, fields: dict[str, Any]) -> bytes:
    out = json.dumps({"type": msg_type, "fields": fields}, separators=(",", ":"),
                     allow_nan=False).encode("utf-8")
    if len(out) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {len(out)} bytes exceeds {MAX_MESSAGE_BYTES}")
    return out


def encoding_of(payload: bytes) -> str:
    """The Zenoh encoding a payload made by `encode` is sent with."""
    return ENCODING_JSON if bytes(payload[:1]) == b"{" else ENCODING_BINARY


def _parse_json(raw: bytes, what: str) -> dict[str, Any]:
    _check_nesting(raw)
    try:
        obj = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant, parse_int=_parse_int)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError(f"{what} is not valid UTF-8 JSON: {exc}") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("type"), str):
        raise ProtocolError(f"{what} must be a JSON object with a string 'type'")
    return obj


def _unpack(data: bytes) -> tuple[str, dict[str, Any], dict[str, np.ndarray]]:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"payload of {len(data)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte cap")
    if data[:1] == b"{":  # the JSON form: error and info only
        message = _parse_json(data, "JSON message")
        if message["type"] not in _JSON_TYPES:
            raise ProtocolError(f"{message['type']!r} messages are binary (only {', '.join(_JSON_TYPES)} are JSON)")
        if set(message) - {"type", "fields"}:
            raise ProtocolError(f"JSON message has keys {sorted(set(message) - {'type', 'fields'})} beside type and fields")
        fields = message.get("fields", {})
        if not isinstance(fields, dict):
            raise ProtocolError("JSON message 'fields' must be an object")
        return message["type"], fields, {}
    if len(data) < _PREFIX.size:
        raise ProtocolError(f"payload of {len(data)} bytes is shorter than the {_PREFIX.size}-byte prefix")
    magic, version, header_len = _PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError("payload does not start with b'TAIL' (not a TAIL protocol message)")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {version} not supported (this side speaks {PROTOCOL_VERSION})")
    if header_len > MAX_HEADER_BYTES or _PREFIX.size + header_len > len(data):
        raise ProtocolError(f"header length {header_len} does not fit the payload of {len(data)} bytes")
    header = _parse_json(data[_PREFIX.size:_PREFIX.size + header_len], "header")
    fields, specs = header.get("fields", {}), header.get("arrays", [])
    if not isinstance(fields, dict) or not isinstance(specs, list):
        raise ProtocolError("header 'fields' must be an object and 'arrays' a list")
    arrays, offset = {}, _PREFIX.size + header_len
    for spec in specs:
        name, arr, offset = _read_array(spec, data, offset)
        if name in arrays:
            raise ProtocolError(f"array {name!r} appears twice")
        arrays[name] = arr
    if offset != len(data):
        raise ProtocolError(f"{len(data) - offset} trailing bytes after the declared arrays")
    return header["type"], fields, arrays


# one left-to-right pass: a string (an unterminated one runs to the end) or a bracket
_JSON_TOKEN = re.compile(rb'"(?:[^"\\]+|\\.)*"?|[\[\]{}]')


def _check_nesting(raw: bytes) -> None:
    """Refuse JSON nested deeper than MAX_JSON_DEPTH before the (recursive) parser sees it."""
    if raw.count(b"[") + raw.count(b"{") <= MAX_JSON_DEPTH:
        return
    depth = 0
    for match in _JSON_TOKEN.finditer(raw):
        token = match.group()
        if token in (b"[", b"{"):
            depth += 1
            if depth > MAX_JSON_DEPTH:
                raise ProtocolError(f"JSON nested deeper than {MAX_JSON_DEPTH} levels")
        elif token in (b"]", b"}"):
            depth -= 1


def _parse_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise ProtocolError(f"header holds an integer of {len(text.lstrip('-'))} digits (at most {MAX_INT_DIGITS})")
    return int(text)


def _reject_constant(name: str):
    raise ProtocolError(f"header contains {name}; non-finite numbers are not allowed")


def _read_array(spec: Any, data: bytes, offset: int) -> tuple[str, np.ndarray, int]:
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
        raise ProtocolError("each array spec must be an object with a string 'name'")
    name, dtype, shape = spec["name"], spec.get("dtype"), spec.get("shape")
    if dtype not in _DTYPES:
        raise ProtocolError(f"array {name!r}: dtype {dtype!r} not allowed (allowed: {', '.join(_DTYPES)})")
    if (not isinstance(shape, list) or len(shape) > 8
            or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d for d in shape)):
        raise ProtocolError(f"array {name!r}: shape must be a list of at most 8 non-negative ints, got {shape!r}")
    left = len(data) - offset
    if any(d > MAX_MESSAGE_BYTES for d in shape) or math.prod(d for d in shape if d) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"array {name!r}: shape {shape} is larger than any message can carry")
    count = math.prod(shape)
    nbytes = count * np.dtype(dtype).itemsize
    if nbytes > left:
        raise ProtocolError(f"array {name!r}: needs {nbytes} bytes, only {left} left (truncated?)")
    arr = np.frombuffer(data, dtype=np.dtype(dtype), count=count, offset=offset).reshape(shape)
    return name, arr, offset + nbytes


# ---------------------------------------------------------------- field checks

def _str(fields: dict, key: str, default: str | None = None, allow_empty: bool = True) -> str:
    value = fields.get(key, default)
    if not isinstance(value, str):
        raise ProtocolError(f"field {key!r} must be a string, got {type(value).__name__}")
    if len(value) > MAX_STRING_CHARS:
        raise ProtocolError(f"field {key!r} is {len(value)} characters, more than {MAX_STRING_CHARS}")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ProtocolError(f"field {key!r} is not valid Unicode (a lone surrogate escape)") from None
    if not allow_empty and not value:
        raise ProtocolError(f"field {key!r} must not be empty")
    return value


def _int(fields: dict, key: str, default: int | None = None, minimum: int | None = None) -> int:
    value = fields.get(key, default)
    if not isinstance(value, int) or isinstance(value, bool):
        raise ProtocolError(f"field {key!r} must be an integer, got {type(value).__name__}")
    if minimum is not None and value < minimum:
        raise ProtocolError(f"field {key!r} must be >= {minimum}, got {value}")
    return value


def _float(fields: dict, key: str, default: float = 0.0) -> float:
    value = fields.get(key, default)
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ProtocolError(f"field {key!r} must be a finite number, got {value!r}")
    return float(value)


def _bool(fields: dict, key: str, default: bool = False) -> bool:
    value = fields.get(key, default)
    if not isinstance(value, bool):
        raise ProtocolError(f"field {key!r} must be true or false, got {value!r}")
    return value


def check_images(images: Any) -> np.ndarray:
    if not isinstance(images, np.ndarray) or images.dtype != np.uint8:
        kind = images.dtype if isinstance(images, np.ndarray) else type(images).__name__
        raise ProtocolError(f"images must be a uint8 array of shape (2, H, W, 3), got {kind}")
    if images.ndim != 4 or images.shape[0] != N_VIEWS or images.shape[3] != 3:
        raise ProtocolError(f"images must have shape (2, H, W, 3) (agentview, eye_in_hand), got {images.shape}")
    h, w = images.shape[1:3]
    if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
        raise ProtocolError(f"image size {h}x{w} outside 1..{MAX_IMAGE_SIDE}")
    return images


def check_vector(arr: Any, name: str, dim: int) -> np.ndarray:
    if not isinstance(arr, np.ndarray) or arr.dtype != np.float32:
        kind = arr.dtype if isinstance(arr, np.ndarray) else type(arr).__name__
        raise ProtocolError(f"{name} must be a float32 array of shape ({dim},), got {kind}")
    if arr.shape != (dim,):
        raise ProtocolError(f"{name} must have shape ({dim},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ProtocolError(f"{name} contains NaN or inf: {arr.tolist()}")
    return arr


# ---------------------------------------------------------------- public API

def encode(msg: Message) -> bytes:
    """Message -> bytes; raises ProtocolError if the message itself is invalid."""
    if isinstance(msg, ActRequest):
        images, state = check_images(_little(msg.images)), check_vector(_little(msg.state), "state", STATE_DIM)
        fields = {"adapter_id": msg.adapter_id, "session_id": msg.session_id, "step": msg.step,
                  "reset": msg.reset, "instruction": msg.instruction, "client_time_ns": msg.client_time_ns}
        _check_request_fields(fields)
        return _pack("act_request", fields, [("images", images), ("state", state)])
    if isinstance(msg, ActReply):
        action = check_vector(_little(msg.action), "action", ACTION_DIM)
        fields = {k: getattr(msg, k) for k in ("adapter_id", "adapter_version", "session_id", "step",
                                                "client_time_ns", "server_ms", "queue_ms", "compute_ms",
                                                "batch_size", "replica_id")}
        return _pack("act_reply", fields, [("action", action)])
    if isinstance(msg, ErrorReply):
        if msg.code not in ERROR_CODES:
            raise ProtocolError(f"error code {msg.code!r} not one of {', '.join(ERROR_CODES)}")
        message = " ".join(str(msg.message).split())[:MAX_STRING_CHARS]  # one line
        fields = {"code": msg.code, "message": message, "session_id": msg.session_id, "step": msg.step}
        if msg.retry_after_ms is not None:
            fields["retry_after_ms"] = int(msg.retry_after_ms)
        return _pack_json("error", fields)
    if isinstance(msg, Info):
        try:
            return _pack_json("info", msg.data)
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ProtocolError):
                raise
            raise ProtocolError(f"info data is not JSON-serialisable with finite numbers: {exc}") from None
    raise ProtocolError(f"cannot encode {type(msg).__name__}")


def _little(arr: Any) -> Any:
    """Big-endian arrays become little-endian ones of the same dtype (the wire is little-endian)."""
    if isinstance(arr, np.ndarray) and arr.dtype.byteorder == ">":
        return arr.astype(arr.dtype.newbyteorder("<"))
    return arr


def _check_request_fields(fields: dict) -> None:
    _str(fields, "adapter_id", allow_empty=False)
    _str(fields, "session_id", allow_empty=False)
    _str(fields, "instruction", "")
    _int(fields, "step", minimum=0)
    _int(fields, "client_time_ns", 0)
    _bool(fields, "reset", False)


def decode(data: bytes, expect: type | tuple[type, ...] | None = None) -> Message:
    """bytes -> message; raises ProtocolError (one line) on anything malformed.

    ``expect`` restricts the accepted message classes, e.g. ``decode(b, ActRequest)``.
    """
    try:
        msg_type, fields, arrays = _unpack(data)
        msg = _build(msg_type, fields, arrays)
    except ProtocolError:
        raise
    except Exception as exc:  # whatever a hostile payload makes the parser raise: still one line
        text = " ".join(str(exc).split())[:200]
        raise ProtocolError(f"undecodable message ({type(exc).__name__}: {text})") from None
    if expect is not None and not isinstance(msg, expect):
        names = expect.__name__ if isinstance(expect, type) else "/".join(t.__name__ for t in expect)
        raise ProtocolError(f"expected {names}, got a {msg_type!r} message")
    return msg


def _need_arrays(msg_type: str, arrays: dict, names: set[str]) -> None:
    if set(arrays) != names:
        raise ProtocolError(f"{msg_type} must carry arrays {sorted(names)}, got {sorted(arrays)}")


def _build(msg_type: str, fields: dict, arrays: dict) -> Message:
    if msg_type == "act_request":
        _need_arrays(msg_type, arrays, {"images", "state"})
        _check_request_fields(fields)
        return ActRequest(adapter_id=fields["adapter_id"], session_id=fields["session_id"],
                          step=fields["step"], images=check_images(arrays["images"]),
                          state=check_vector(arrays["state"], "state", STATE_DIM),
                          instruction=fields.get("instruction", ""), reset=fields.get("reset", False),
                          client_time_ns=fields.get("client_time_ns", 0))
    if msg_type == "act_reply":
        _need_arrays(msg_type, arrays, {"action"})
        return ActReply(action=check_vector(arrays["action"], "action", ACTION_DIM),
                        adapter_id=_str(fields, "adapter_id"),
                        adapter_version=_int(fields, "adapter_version"),
                        session_id=_str(fields, "session_id", ""), step=_int(fields, "step", 0),
                        client_time_ns=_int(fields, "client_time_ns", 0),
                        server_ms=_float(fields, "server_ms"), queue_ms=_float(fields, "queue_ms"),
                        compute_ms=_float(fields, "compute_ms"),
                        batch_size=_int(fields, "batch_size", 1, minimum=1),
                        replica_id=_str(fields, "replica_id", ""))
    if msg_type == "error":
        _need_arrays(msg_type, arrays, set())
        code = _str(fields, "code")
        if code not in ERROR_CODES:
            raise ProtocolError(f"error code {code!r} not one of {', '.join(ERROR_CODES)}")
        retry = fields.get("retry_after_ms")
        return ErrorReply(code=code, message=_str(fields, "message", ""),
                          session_id=_str(fields, "session_id", ""), step=_int(fields, "step", -1),
                          retry_after_ms=None if retry is None else _int(fields, "retry_after_ms", minimum=0))
    if msg_type == "info":
        _need_arrays(msg_type, arrays, set())
        return Info(data=fields)
    raise ProtocolError(f"unknown message type {msg_type!r}")


def encode_info(data: dict[str, Any]) -> bytes:
    return encode(Info(data=data))


def decode_info(data: bytes) -> dict[str, Any]:
    """Decode an ``info`` message, or raise ProtocolError (an ErrorReply becomes its message)."""
    msg = decode(data)
    if isinstance(msg, ErrorReply):
        raise ProtocolError(f"server error {msg.code}: {msg.message}")
    if not isinstance(msg, Info):
        raise ProtocolError(f"expected an info message, got {type(msg).__name__}")
    return msg.data
