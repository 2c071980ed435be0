"""Wire schema: round trips and every rejection case (no torch, no Zenoh)."""
import json
import struct
import subprocess
import sys

import numpy as np
import pytest

from tail_client import protocol as P


def _request(**overrides):
    fields = dict(adapter_id="spatial", session_id="s1", step=3,
                  images=np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8),
                  state=np.arange(9, dtype=np.float32), instruction="put the bowl on the plate",
                  reset=True, client_time_ns=123)
    fields.update(overrides)
    return P.ActRequest(**fields)


def _raw(msg_type, fields, arrays):
    """Hand-built message, bypassing encode()'s own checks."""
    specs, blobs = [], []
    for name, dtype, shape, blob in arrays:
        specs.append({"name": name, "dtype": dtype, "shape": shape})
        blobs.append(blob)
    header = json.dumps({"type": msg_type, "fields": fields, "arrays": specs}).encode()
    return struct.pack("<4sHI", b"TAIL", 1, len(header)) + header + b"".join(blobs)


def _good_request_raw(**field_overrides):
    fields = dict(adapter_id="a", session_id="s", step=0, reset=False, instruction="", client_time_ns=0)
    fields.update(field_overrides)
    return fields


def test_request_round_trip():
    req = _request()
    out = P.decode(P.encode(req), P.ActRequest)
    assert out.adapter_id == "spatial" and out.session_id == "s1" and out.step == 3
    assert out.reset is True and out.instruction == req.instruction and out.client_time_ns == 123
    np.testing.assert_array_equal(out.images, req.images)
    np.testing.assert_array_equal(out.state, req.state)
    assert out.images.dtype == np.uint8 and out.state.dtype == np.float32


def test_reply_error_info_round_trip():
    rep = P.ActReply(action=np.linspace(-1, 1, 7, dtype=np.float32), adapter_id="x", adapter_version=4,
                     session_id="s", step=9, client_time_ns=5, server_ms=1.5, queue_ms=0.25,
                     compute_ms=1.0, batch_size=3, replica_id="r0")
    out = P.decode(P.encode(rep), P.ActReply)
    np.testing.assert_array_equal(out.action, rep.action)
    assert (out.adapter_version, out.batch_size, out.replica_id, out.server_ms) == (4, 3, "r0", 1.5)
    err = P.decode(P.encode(P.ErrorReply("bad_step", "step 5\nexpected 4", "s", 5)), P.ErrorReply)
    assert err.code == "bad_step" and err.message == "step 5 expected 4" and err.step == 5
    assert P.decode_info(P.encode_info({"ok": True, "n": [1, 2]})) == {"ok": True, "n": [1, 2]}


def test_error_and_info_are_plain_json_and_act_messages_binary():
    info = P.encode_info({"status": "ok", "adapters": [{"id": "a" * 100}] * 1000})  # > the binary header cap
    assert json.loads(info) == {"type": "info", "fields": {"status": "ok", "adapters": [{"id": "a" * 100}] * 1000}}
    err = P.encode(P.ErrorReply("bad_request", "payload of 300 bytes", "s", 3))
    assert json.loads(err)["fields"] == {"code": "bad_request", "message": "payload of 300 bytes",
                                         "session_id": "s", "step": 3}
    assert P.encoding_of(info) == P.encoding_of(err) == "application/json"
    assert P.encoding_of(P.encode(_request())) == "application/octet-stream"
    for bad, match in [(b'{"type": "act_request", "fields": {}}', "binary"),
                       (b'{"type": "info", "fields": [1]}', "object"),
                       (b'{"type": "info", "fields": {}, "arrays": []}', "beside"),
                       (b'{"type": "info"', "JSON"), (b"{" * 40 + b"}" * 40, "nested"),
                       (b'{"type": "error", "fields": {"code": "nope"}}', "error code")]:
        with pytest.raises(P.ProtocolError, match=match):
            P.decode(bad)


def test_big_endian_input_is_normalised():
    req = _request(state=np.arange(9, dtype=">f4"))
    out = P.decode(P.encode(req))
    np.testing.assert_array_equal(out.state, np.arange(9, dtype=np.float32))


@pytest.mark.parametrize("data, words", [
    (b"", "shorter"),
    (b"JUNKJUNKJUNK", "b'TAIL'"),
    (struct.pack("<4sHI", b"TAIL", 2, 2) + b"{}", "version 2"),
    (struct.pack("<4sHI", b"TAIL", 1, 100) + b"{}", "header length"),
    (struct.pack("<4sHI", b"TAIL", 1, 3) + b"{x}", "not valid UTF-8 JSON"),
    (struct.pack("<4sHI", b"TAIL", 1, 2) + b"[]", "JSON object"),
    (b"TAIL" + b"\0" * (P.MAX_MESSAGE_BYTES + 1), "cap"),
])
def test_bad_encoding_rejected(data, words):
    with pytest.raises(P.ProtocolError, match=words.replace("(", r"\(").replace("'", "'")):
        P.decode(data)


def test_not_bytes_rejected():
    with pytest.raises(P.ProtocolError, match="must be bytes"):
        P.decode("a string")


def _img(shape=(2, 8, 8, 3), dtype="|u1"):
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    return ("images", dtype, list(shape), b"\0" * n)


def _state(values=None, dtype="<f4", shape=(9,)):
    arr = np.zeros(shape, dtype=np.dtype(dtype)) if values is None else np.asarray(values, dtype=np.dtype(dtype))
    return ("state", dtype, list(shape), arr.tobytes())


@pytest.mark.parametrize("fields, arrays, words", [
    (_good_request_raw(), [_img((2, 8, 8)), _state()], r"shape \(2, H, W, 3\)"),
    (_good_request_raw(), [_img((3, 8, 8, 3)), _state()], r"shape \(2, H, W, 3\)"),
    (_good_request_raw(), [_img((2, 8, 8, 4)), _state()], r"shape \(2, H, W, 3\)"),
    (_good_request_raw(), [_img((2, 600, 8, 3)), _state()], "outside"),
    (_good_request_raw(), [_img(dtype="<f4"), _state()], "uint8"),
    (_good_request_raw(), [_img(dtype="<f8"), _state()], "not allowed"),
    (_good_request_raw(), [_img(), _state(shape=(8,))], r"shape \(9,\)"),
    (_good_request_raw(), [_img(), _state([np.nan] + [0] * 8)], "NaN or inf"),
    (_good_request_raw(), [_img(), _state([np.inf] + [0] * 8)], "NaN or inf"),
    (_good_request_raw(), [_img()], "must carry arrays"),
    (_good_request_raw(adapter_id=""), [_img(), _state()], "must not be empty"),
    (_good_request_raw(session_id=7), [_img(), _state()], "must be a string"),
    (_good_request_raw(step=-1), [_img(), _state()], ">= 0"),
    (_good_request_raw(step=1.5), [_img(), _state()], "integer"),
    (_good_request_raw(reset="yes"), [_img(), _state()], "true or false"),
    (_good_request_raw(instruction="x" * 5000), [_img(), _state()], "characters"),
])
def test_bad_request_rejected(fields, arrays, words):
    with pytest.raises(P.ProtocolError, match=words):
        P.decode(_raw("act_request", fields, arrays))


def test_truncated_and_trailing_bytes_rejected():
    data = P.encode(_request())
    with pytest.raises(P.ProtocolError, match="truncated"):
        P.decode(data[:-10])
    with pytest.raises(P.ProtocolError, match="trailing"):
        P.decode(data + b"xx")


def test_nan_in_header_and_unknown_type_rejected():
    header = b'{"type":"info","fields":{"x":NaN},"arrays":[]}'
    with pytest.raises(P.ProtocolError, match="non-finite"):
        P.decode(struct.pack("<4sHI", b"TAIL", 1, len(header)) + header)
    with pytest.raises(P.ProtocolError, match="unknown message type"):
        P.decode(_raw("exec", {}, []))
    with pytest.raises(P.ProtocolError, match="expected ActRequest"):
        P.decode(P.encode_info({}), P.ActRequest)


def test_encode_rejects_invalid_messages():
    with pytest.raises(P.ProtocolError, match="NaN"):
        P.encode(_request(state=np.full(9, np.nan, dtype=np.float32)))
    with pytest.raises(P.ProtocolError, match="float32"):
        P.encode(_request(state=np.zeros(9)))
    with pytest.raises(P.ProtocolError, match="error code"):
        P.encode(P.ErrorReply("nope", "x"))
    with pytest.raises(P.ProtocolError, match="exceeds"):
        P.encode(P.Info({"blob": "x" * (P.MAX_MESSAGE_BYTES + 1)}))
    with pytest.raises(P.ProtocolError, match="JSON"):
        P.encode(P.Info({"x": float("nan")}))


def test_keys():
    keys = P.Keys("lab/robot1")
    assert keys.act == "lab/robot1/act" and keys.alive("r0") == "lab/robot1/alive/r0"
    assert keys.replica("r0", "act") == "lab/robot1/replica/r0/act"
    assert keys.replica_from_alive("lab/robot1/alive/r0") == "r0"
    with pytest.raises(P.ProtocolError, match="namespace"):
        P.Keys("a/*")


def test_tail_client_imports_without_torch():
    code = ("import sys; import tail_client.client, tail_client.context, tail_client.protocol, "
            "tail_client.zenoh_config; assert 'torch' not in sys.modules; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_fuzzed_messages_only_raise_protocol_error():
    """Random bytes, bit flips and header edits never raise anything but ProtocolError."""
    rng = np.random.default_rng(0)
    good = P.encode(_request(images=np.zeros((2, 8, 8, 3), np.uint8)))
    n = struct.unpack_from("<I", good, 6)[0]
    header = json.loads(good[10:10 + n])
    variants = [rng.bytes(int(k)) for k in rng.integers(0, 400, 100)]
    for _ in range(300):
        data = bytearray(good)
        for pos in rng.integers(0, len(data), rng.integers(1, 6)):
            data[pos] = int(rng.integers(0, 256))
        variants.append(bytes(data))
    for key, value in [("shape", [2, 8, 8, -3]), ("shape", "x"), ("shape", [10**9, 10**9]), ("dtype", "<f2"),
                       ("name", 5), ("shape", [2, 8, 8, 3, 1, 1, 1, 1, 1])]:
        h = json.loads(json.dumps(header))
        h["arrays"][0][key] = value
        body = json.dumps(h).encode()
        variants.append(struct.pack("<4sHI", b"TAIL", 1, len(body)) + body + good[10 + n:])
    for data in variants:
        try:
            P.decode(data)
        except P.ProtocolError:
            pass
