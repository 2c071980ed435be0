"""An act request built from docs/INTERFACES.md alone: raw zenoh calls, struct and json, no
project import (not even numpy). Usage: python -I raw_act.py ENDPOINT [NAMESPACE]
(ENDPOINT: tail-serve's socket, unixsock-stream/<run dir>/<port>.sock, or any Zenoh endpoint)

Prints one JSON line: the health it read, the reply's type and fields, and the action.
"""
import json
import struct
import sys

import zenoh

PREFIX = struct.Struct("<4sHI")  # magic, version, header length


def pack(msg_type: str, fields: dict, arrays: list) -> bytes:
    """arrays: (name, dtype, shape, raw bytes) in wire order."""
    header = {"type": msg_type, "fields": fields,
              "arrays": [{"name": n, "dtype": d, "shape": list(s)} for n, d, s, _ in arrays]}
    head = json.dumps(header, separators=(",", ":")).encode()
    return PREFIX.pack(b"TAIL", 1, len(head)) + head + b"".join(raw for *_, raw in arrays)


def unpack(payload: bytes) -> tuple[dict, dict]:
    if payload[:1] == b"{":  # error and info messages are plain JSON
        return json.loads(payload.decode()), {}
    magic, version, n = PREFIX.unpack_from(payload)
    assert magic == b"TAIL" and version == 1, (magic, version)
    header = json.loads(payload[PREFIX.size:PREFIX.size + n].decode())
    arrays, offset = {}, PREFIX.size + n
    for spec in header["arrays"]:
        count = 1
        for d in spec["shape"]:
            count *= d
        size = {"|u1": 1, "<f4": 4}[spec["dtype"]] * count
        raw = payload[offset:offset + size]
        arrays[spec["name"]] = list(struct.unpack(f"<{count}f", raw)) if spec["dtype"] == "<f4" else raw
        offset += size
    assert offset == len(payload), "trailing bytes"
    return header, arrays


ENCODINGS = {}  # key -> the Zenoh encoding of its reply


def get(session, key: str, payload: bytes | None = None) -> bytes:
    kwargs = {} if payload is None else {"payload": payload, "encoding": "application/octet-stream"}
    for reply in session.get(key, timeout=30.0, **kwargs):
        if reply.ok is None:
            raise SystemExit(f"error reply on {key}: {reply.err.payload.to_bytes()!r}")
        ENCODINGS[key] = str(reply.ok.encoding)
        return reply.ok.payload.to_bytes()
    raise SystemExit(f"no reply on {key}")


def main() -> None:
    endpoint, ns = sys.argv[1], (sys.argv[2] if len(sys.argv) > 2 else "tail")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    try:
        health_header, _ = unpack(get(session, f"{ns}/health"))
        size = health_header["fields"]["image_size"]
        images = bytes((i * 7) % 256 for i in range(2 * size * size * 3))   # (2, H, W, 3) uint8
        state = struct.pack("<9f", 0.0, 0.1, 0.0, -2.0, 0.0, 2.2, 0.8, 0.04, -0.04)
        request = pack("act_request",
                       {"adapter_id": "base", "session_id": "raw-client", "step": 0, "reset": True,
                        "instruction": "pick up the black bowl", "client_time_ns": 123},
                       [("images", "|u1", (2, size, size, 3), images), ("state", "<f4", (9,), state)])
        header, arrays = unpack(get(session, f"{ns}/act", request))
        print(json.dumps({"health_type": health_header["type"], "image_size": size, "type": header["type"],
                          "fields": header["fields"], "action": arrays.get("action"),
                          "encodings": ENCODINGS}))
    finally:
        session.close()
    project = {"server", "policy", "adapters", "trainer", "sim_client", "bench", "numpy", "torch"}
    loaded = sorted(project & {m.split(".")[0] for m in sys.modules})
    assert not loaded, f"imported {loaded}"


if __name__ == "__main__":
    main()
