"""Clients that are not this project's Python: a raw-zenoh client written from
docs/INTERFACES.md alone, and the tail-client distribution installed into a bare venv
(no torch), both acting against a real tail-serve on loopback."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from bench.testkit import make_adapter, make_base
from tail_client.zenoh_config import local_endpoint
from tests.server_fixtures import served_folder

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parent.parent
CLIENTS = Path(__file__).resolve().parent / "wire_clients"


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("wire")
    folder = root / "adapters"
    folder.mkdir()
    model, fp = make_base(root / "base.safetensors")
    make_adapter(folder / "spatial.safetensors", model, fp, "lora", seed=1)
    with served_folder(root / "base.safetensors", folder, root / "serve.log") as served:
        yield {"root": root, "endpoint": local_endpoint(served.port)}
    assert served.proc.stop() == 0, served.proc.log()[-2000:]   # stopped already: its exit code


def test_raw_zenoh_client_from_the_document_gets_an_action(served):
    # -I: isolated mode, neither the repository nor the script's folder is on sys.path
    res = subprocess.run([sys.executable, "-I", str(CLIENTS / "raw_act.py"), served["endpoint"]],
                         capture_output=True, text=True, timeout=120, cwd=served["root"])
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["health_type"] == "info" and out["type"] == "act_reply", out
    assert out["fields"]["adapter_id"] == "base" and out["fields"]["client_time_ns"] == 123
    assert len(out["action"]) == 7 and all(-1e6 < a < 1e6 for a in out["action"])
    assert out["encodings"] == {"tail/health": "application/json", "tail/act": "application/octet-stream"}, out


def test_generic_zenoh_tools_read_health_adapters_errors_and_events_as_json(served):
    """What zenoh-python's z_get / z_sub examples do: print payload.to_string() and the
    encoding. Health, the adapter listing, an error reply and an adapter event are plain JSON."""
    import time

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([served["endpoint"]]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    try:
        def z_get(key: str, payload: bytes | None = None) -> tuple[str, dict]:
            kwargs = {} if payload is None else {"payload": payload}
            for reply in session.get(key, timeout=20.0, **kwargs):
                assert reply.ok is not None, reply.err.payload.to_string()
                return str(reply.ok.encoding), json.loads(reply.ok.payload.to_string())
            pytest.fail(f"no reply on {key}")

        events: list[tuple[str, dict]] = []
        sub = session.declare_subscriber(
            "tail/events", lambda s: events.append((str(s.encoding), json.loads(s.payload.to_string()))))
        time.sleep(1.0)
        enc, health = z_get("tail/health")
        assert enc == "application/json" and health["type"] == "info" and health["fields"]["status"] == "ok"
        enc, listing = z_get("tail/adapters")
        assert enc == "application/json" and "spatial" in [a["id"] for a in listing["fields"]["adapters"]]
        # a length byte >= 0x80 was what broke the examples' to_string(): a long garbage request
        enc, error = z_get("tail/act", b"\xff" * 300)
        assert enc == "application/json" and error["type"] == "error", error
        assert error["fields"]["code"] == "bad_request" and "\n" not in error["fields"]["message"]
        # a foreign file dropped into the folder: its rejection is published as JSON
        (served["root"] / "adapters" / "foreign.safetensors").write_bytes(b"\x80" * 64)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any(e[1]["fields"].get("event") == "rejected" for e in events):
            time.sleep(0.2)
        sub.undeclare()
        rejected = [e for e in events if e[1]["fields"].get("event") == "rejected"]
        assert rejected and rejected[0][0] == "application/json", events
        (served["root"] / "adapters" / "foreign.safetensors").unlink()
    finally:
        session.close()


def test_tail_client_installs_into_a_bare_venv_and_acts(served, tmp_path):
    # a copy, as a fresh clone has it (git's files only): the install must leave it as it was
    src = tmp_path / "tail_client"
    shutil.copytree(ROOT / "tail_client", src, ignore=shutil.ignore_patterns("__pycache__"))
    before = sorted(p.relative_to(src) for p in src.rglob("*"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    pip = subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                          "-c", str(ROOT / "constraints.txt"), str(src)],
                         capture_output=True, text=True, timeout=600)
    assert pip.returncode == 0, pip.stderr[-2000:]
    assert sorted(p.relative_to(src) for p in src.rglob("*")) == before  # no build/, no egg-info
    listed = subprocess.run([str(py), "-m", "pip", "list", "--format", "json"], capture_output=True, text=True,
                            check=True).stdout
    names = {p["name"].lower() for p in json.loads(listed)}
    assert {"tail-client", "eclipse-zenoh", "numpy"} <= names and "torch" not in names, names
    res = subprocess.run([str(py), "-I", str(CLIENTS / "robot_act.py"), served["endpoint"], "spatial"],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["client_package"].startswith(str(venv)), out
    assert out["modules"] == ["__init__.py", "client.py", "context.py", "protocol.py", "zenoh_config.py"], out
    assert out["adapter_id"] == "spatial" and out["adapter_version"] == 1 and out["steps"] == [0, 1, 2]
    assert len(out["action"]) == 7
