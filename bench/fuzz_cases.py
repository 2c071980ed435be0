"""Hostile act payloads from a seeded generator, and a runner that sends them to a real tail-serve.

`cases(seed, n)` yields (kind, payload) pairs: first every named case (the requests that
once made tail-serve exit: a 5,000-digit integer, JSON nested 30,000 deep, shapes such as
[0, 10**30] and [0, 2**62, 2**62], a finite state of 1e25 whose action is NaN; and the
other malformed shapes of a message), then random draws: byte flips, cuts and splices of
valid messages, wrong field types, wrong arrays, valid requests with extreme values,
out-of-order steps. `run(client, replica, payloads)` sends each one and classifies the
answer: an act reply, an error reply by code, a reply we cannot decode, or none.
Imports neither torch nor zenoh.
"""
from __future__ import annotations

import json
import struct
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from tail_client.protocol import (MAX_HEADER_BYTES, MAX_MESSAGE_BYTES, PROTOCOL_VERSION, ActReply, ActRequest,
                                  ErrorReply, ProtocolError, decode)

_PREFIX = struct.Struct("<4sHI")


def _frame(header: bytes, body: bytes = b"", magic: bytes = b"TAIL", version: int = PROTOCOL_VERSION,
           length: int | None = None) -> bytes:
    return _PREFIX.pack(magic, version, len(header) if length is None else length) + header + body


def _message(fields: dict, arrays: list[tuple[str, str, list, bytes]], msg_type: str = "act_request") -> bytes:
    specs = [{"name": n, "dtype": d, "shape": s} for n, d, s, _ in arrays]
    header = json.dumps({"type": msg_type, "fields": fields, "arrays": specs}).encode()
    return _frame(header, b"".join(b for *_, b in arrays))


class Generator:
    """Payloads for one server's image size; every draw depends only on the seed."""

    def __init__(self, seed: int = 0, image_size: int = 128, adapters: tuple[str, ...] = ("base",)):
        self.rng = np.random.default_rng(seed)
        self.size = image_size
        self.adapters = adapters
        self.n = 0

    # ------------------------------------------------------------ pieces
    def fields(self, **over) -> dict:
        self.n += 1
        out = {"adapter_id": str(self.rng.choice(self.adapters)), "session_id": f"fuzz-{self.n}", "step": 0,
               "reset": False, "instruction": "pick up the bowl", "client_time_ns": 0}
        out.update(over)
        return out

    def images(self, size: int | None = None) -> bytes:
        size = size or self.size
        return self.rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8).tobytes()

    def state(self, values=None) -> bytes:
        v = self.rng.standard_normal(9) if values is None else values
        return np.asarray(v, dtype="<f4").tobytes()

    def arrays(self, images: bytes | None = None, state: bytes | None = None) -> list:
        s = self.size
        return [("images", "|u1", [2, s, s, 3], self.images() if images is None else images),
                ("state", "<f4", [9], self.state() if state is None else state)]

    def valid(self, **over) -> bytes:
        return _message(self.fields(**over), self.arrays())

    # ------------------------------------------------------------ the named cases
    def named(self) -> list[tuple[str, bytes]]:
        s, f = self.size, self.fields
        deep = b"[" * 30000 + b"]" * 30000
        return [
            ("valid", self.valid()),
            ("int_5000_digits", _frame(b'{"type":"act_request","fields":{"step":' + b"7" * 5000 + b'},"arrays":[]}')),
            ("json_depth_30000", _frame(deep)),
            ("json_depth_in_fields", _frame(b'{"type":"act_request","fields":{"x":' + b"[" * 5000 + b"]" * 5000
                                            + b"}}")),
            ("shape_0_1e30", _message(f(), [("images", "|u1", [0, 10**30], b""), ("state", "<f4", [9], self.state())])),
            ("shape_0_2e62_2e62", _message(f(), [("images", "|u1", [0, 2**62, 2**62], b""),
                                                 ("state", "<f4", [9], self.state())])),
            ("shape_0_8x4M", _message(f(), [("images", "|u1", [0] + [MAX_MESSAGE_BYTES] * 7, b""),
                                           ("state", "<f4", [9], self.state())])),
            ("state_1e25", _message(f(), self.arrays(state=self.state([1e25] * 9)))),
            ("state_3e38", _message(f(), self.arrays(state=self.state([3e38, -3e38] * 4 + [3e38])))),
            ("state_nan", _message(f(), self.arrays(state=self.state([float("nan")] * 9)))),
            ("empty", b""),
            ("magic_only", b"TAIL"),
            ("wrong_magic", _frame(b"{}", magic=b"LIAT")),
            ("wrong_version", _frame(b"{}", version=99)),
            ("header_length_lies", _frame(b"{}", length=2**32 - 1)),
            ("header_too_big", _frame(b" " * (MAX_HEADER_BYTES + 1))),
            ("header_not_utf8", _frame(b"\xff\xfe{}")),
            ("header_not_object", _frame(b"[1,2,3]")),
            ("header_nan", _frame(b'{"type":"act_request","fields":{"step":NaN},"arrays":[]}')),
            ("message_over_cap", _frame(b"{}", b"\0" * MAX_MESSAGE_BYTES)),
            ("type_info", _message({"x": 1}, [], "info")),
            ("type_reply", _message({}, [("action", "<f4", [7], self.state()[:28])], "act_reply")),
            ("type_unknown", _message({}, [], "act_please")),
            ("no_arrays", _message(f(), [])),
            ("dtype_f8", _message(f(), [("images", "|u1", [2, s, s, 3], self.images()),
                                        ("state", "<f8", [9], np.zeros(9).tobytes())])),
            ("dtype_object", _message(f(), [("images", "|O", [1], b"\0" * 8), ("state", "<f4", [9], self.state())])),
            ("big_endian", _message(f(), [("images", "|u1", [2, s, s, 3], self.images()),
                                          ("state", ">f4", [9], np.zeros(9, ">f4").tobytes())])),
            ("duplicate_array", _message(f(), self.arrays() + [("state", "<f4", [9], self.state())])),
            ("image_size_wrong", _message(f(), [("images", "|u1", [2, 16, 16, 3], self.images(16)),
                                                ("state", "<f4", [9], self.state())])),
            ("image_size_huge", _message(f(), [("images", "|u1", [2, 600, 600, 3], b"\0" * (2 * 600 * 600 * 3)),
                                               ("state", "<f4", [9], self.state())])),
            ("truncated_body", self.valid()[:-100]),
            ("trailing_bytes", self.valid() + b"\0" * 16),
            ("step_negative", self.valid(step=-1)),
            ("step_string", self.valid(step="0")),
            ("step_float", self.valid(step=0.5)),
            ("step_bool", self.valid(step=True)),
            ("step_24_digits", self.valid(step=10**23, reset=True)),
            ("step_skips", self.valid(step=5)),
            ("session_empty", self.valid(session_id="")),
            ("session_long", self.valid(session_id="s" * 5000)),
            ("adapter_unknown", self.valid(adapter_id="no-such-adapter")),
            ("adapter_path", self.valid(adapter_id="../../etc/passwd")),
            ("instruction_long", self.valid(instruction="x" * 2048)),
            ("instruction_unicode", self.valid(instruction="\u202e\U0001f916\0\ud7ff" * 100)),
            ("instruction_surrogate", self.valid(instruction="pick \ud800 up")),
            ("session_surrogate", self.valid(session_id="\udfff")),
            ("fields_not_object", _frame(b'{"type":"act_request","fields":[],"arrays":[]}')),
            ("arrays_not_list", _frame(b'{"type":"act_request","fields":{},"arrays":{}}')),
            ("spec_not_object", _frame(b'{"type":"act_request","fields":{},"arrays":[1]}')),
            ("shape_negative", _message(f(), [("images", "|u1", [-2, s, s, 3], b""),
                                              ("state", "<f4", [9], self.state())])),
            ("shape_float", _message(f(), [("images", "|u1", [2.0, s, s, 3], b""),
                                           ("state", "<f4", [9], self.state())])),
            ("shape_deep_list", _message(f(), [("images", "|u1", [[2]], b""), ("state", "<f4", [9], self.state())])),
        ]

    # ------------------------------------------------------------ random draws
    def mutated(self) -> tuple[str, bytes]:
        base = bytearray(self.valid(step=0))
        how = int(self.rng.integers(0, 9))
        if how == 0:                                         # flip a few header bytes
            for _ in range(int(self.rng.integers(1, 8))):
                i = int(self.rng.integers(0, min(len(base), 400)))
                base[i] = int(self.rng.integers(0, 256))
            return "flip_header", bytes(base)
        if how == 1:                                         # flip bytes anywhere
            arr = np.frombuffer(bytes(base), dtype=np.uint8).copy()
            idx = self.rng.integers(0, len(arr), int(self.rng.integers(1, 64)))
            arr[idx] = self.rng.integers(0, 256, len(idx), dtype=np.uint8)
            return "flip_any", arr.tobytes()
        if how == 2:
            return "cut", bytes(base[: int(self.rng.integers(0, len(base)))])
        if how == 3:
            return "random_bytes", self.rng.bytes(int(self.rng.integers(0, 4096)))
        if how == 4:                                         # a random JSON value in a field
            key = str(self.rng.choice(["adapter_id", "session_id", "step", "reset", "instruction", "client_time_ns"]))
            return f"field_{key}", self.valid(**{key: self._json_value()})
        if how == 5:                                         # a random array spec
            shape = [int(x) for x in self.rng.integers(-3, 300, int(self.rng.integers(0, 9)))]
            dtype = str(self.rng.choice(["|u1", "<f4", "<i8", "|b1", "<f2", ">u2"]))
            return "array_spec", _message(self.fields(), [("images", dtype, shape, self.rng.bytes(
                int(self.rng.integers(0, 2048)))), ("state", "<f4", [9], self.state())])
        if how == 6:                                         # valid, extreme finite values
            scale = float(10.0 ** self.rng.integers(-40, 39))
            return "extreme_state", _message(self.fields(), self.arrays(state=self.state(
                np.clip(self.rng.standard_normal(9) * scale, -3.4e38, 3.4e38))))
        if how == 7:                                         # a session's steps, sometimes out of order
            return "valid_step", self.valid(session_id=f"fuzz-steps-{int(self.rng.integers(0, 8))}",
                                            step=int(self.rng.integers(0, 4)), reset=bool(self.rng.random() < 0.3))
        return "valid", self.valid()

    def _json_value(self):
        pick = int(self.rng.integers(0, 8))
        return [None, True, -1, 10**20, 1.5e300, "x" * int(self.rng.integers(0, 3000)),
                [1, [2, [3]]], {"a": {"b": 1}}][pick]


def cases(seed: int, n: int, image_size: int = 128,
          adapters: tuple[str, ...] = ("base",)) -> Iterator[tuple[str, bytes]]:
    """n payloads: every named case first (cycled if n is smaller than their count), then random draws."""
    gen = Generator(seed, image_size, adapters)
    named = gen.named()
    for i in range(n):
        yield named[i] if i < len(named) else gen.mutated()


@dataclass
class Tally:
    sent: int = 0
    answered: int = 0                 # any decodable TAIL reply
    actions: int = 0
    errors: Counter = field(default_factory=Counter)    # error code -> count
    undecodable: int = 0              # a reply that is not a TAIL message
    unanswered: int = 0               # timeout: no reply at all
    non_finite_actions: int = 0       # an act reply with NaN/inf (must stay 0)
    by_kind: dict = field(default_factory=dict)         # kind -> Counter of outcomes
    seconds: float = 0.0

    def merge(self, other: "Tally") -> None:
        for name in ("sent", "answered", "actions", "undecodable", "unanswered", "non_finite_actions"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.errors.update(other.errors)
        for kind, outcomes in other.by_kind.items():
            self.by_kind.setdefault(kind, Counter()).update(outcomes)

    def as_dict(self) -> dict:
        return {"sent": self.sent, "answered": self.answered, "act_replies": self.actions,
                "error_replies": dict(sorted(self.errors.items())), "undecodable_replies": self.undecodable,
                "unanswered": self.unanswered, "non_finite_actions": self.non_finite_actions,
                "seconds": round(self.seconds, 2)}


def classify(data: bytes) -> str:
    try:
        msg = decode(data, (ActReply, ErrorReply))
    except ProtocolError:
        return "undecodable"
    if isinstance(msg, ErrorReply):
        return msg.code
    return "act" if np.isfinite(msg.action).all() else "non_finite_action_sent"


def run(client, replica: str, payloads, timeout_s: float = 10.0, tally: Tally | None = None) -> Tally:
    """Send each (kind, payload) to the replica's act key; count what comes back."""
    from tail_client.client import PolicyError

    tally = tally or Tally()
    start = time.perf_counter()
    for kind, payload in payloads:
        tally.sent += 1
        try:
            outcome = classify(client.act_raw(payload, replica, timeout_s=timeout_s))
        except PolicyError as exc:
            outcome = "unanswered" if exc.code == "timeout" else f"client_{exc.code}"
        tally.by_kind.setdefault(kind, Counter())[outcome] += 1
        if outcome == "unanswered" or outcome.startswith("client_"):
            tally.unanswered += 1
        elif outcome == "undecodable":
            tally.undecodable += 1
        elif outcome == "act":
            tally.answered += 1
            tally.actions += 1
        elif outcome == "non_finite_action_sent":
            tally.answered += 1
            tally.non_finite_actions += 1
        else:
            tally.answered += 1
            tally.errors[outcome] += 1
    tally.seconds += time.perf_counter() - start
    return tally


def probe_request(image_size: int = 128, adapter_id: str = "base", session_id: str = "fuzz-probe") -> ActRequest:
    """The same valid step-0 request every time: its action before and after fuzzing must agree."""
    rng = np.random.default_rng(12345)
    images = rng.integers(0, 256, (2, image_size, image_size, 3), dtype=np.uint8)
    return ActRequest(adapter_id, session_id, 0, images, rng.standard_normal(9).astype(np.float32),
                      "pick up the bowl", reset=True)
