"""docs/zenoh's mutual-TLS + access-control example, on loopback with generated certificates.

A real tail-serve with docs/zenoh/tls-server.json5, robots with tls-client.json5: a robot
with its certificate is served; one without a certificate, or dialing plain TCP, never
sees the server; a peer holding a valid robot certificate that declares a fake
`tail/alive/evil` token and a `tail/replica/evil/act` queryable takes no session.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from bench.testkit import ServerProcess, make_base
from tail_client.client import PolicyClient, PolicyError
from tail_client.zenoh_config import client_settings, free_port
from tests.server_fixtures import request

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")]
DOCS = Path(__file__).resolve().parent.parent / "docs" / "zenoh"


def _config(name: str, certs: Path, port: int, out: Path, drop: tuple[str, ...] = ()) -> Path:
    text = (DOCS / name).read_text().replace('"certs/', f'"{certs}/').replace("127.0.0.1:7447", f"127.0.0.1:{port}")
    out.write_text("\n".join(line for line in text.splitlines() if not any(d in line for d in drop)))
    return out


@pytest.fixture(scope="module")
def tls(tmp_path_factory):
    root = tmp_path_factory.mktemp("tls")
    certs = root / "certs"
    subprocess.run(["sh", str(DOCS / "make-certs.sh"), str(certs)], check=True, capture_output=True,
                   env={"DAYS": "2", "PATH": "/usr/bin:/bin"})
    (root / "adapters").mkdir()
    make_base(root / "base.safetensors")
    port = free_port()
    server_cfg = _config("tls-server.json5", certs, port, root / "server.json5")
    proc = ServerProcess(root / "base.safetensors", root / "adapters", port, root / "serve.log", replica_id="secure",
                         extra=["--zenoh-config", str(server_cfg)]).start()
    client_cfg = _config("tls-client.json5", certs, port, root / "client.json5")
    client = PolicyClient("tail", client_settings(config_file=str(client_cfg)), timeout_s=20)
    try:
        client.wait_for_replicas(timeout_s=60)
    except PolicyError:
        proc.stop()
        client.close()
        pytest.fail("server did not come up over TLS: " + proc.log()[-3000:])
    yield {"root": root, "certs": certs, "port": port, "client": client, "proc": proc}
    client.close()
    assert proc.stop() == 0, proc.log()[-2000:]


def test_robot_with_certificate_is_served(tls):
    reply = tls["client"].act(request("base", "tls-ok", 0, np.random.default_rng(0)))
    assert reply.replica_id == "secure" and np.isfinite(reply.action).all()
    assert tls["client"].health()["status"] == "ok"


@pytest.mark.parametrize("how", ["no certificate", "plain tcp"])
def test_peer_without_certificate_cannot_connect(tls, how):
    root, port = tls["root"], tls["port"]
    if how == "no certificate":
        cfg = _config("tls-client.json5", tls["certs"], port, root / "nocert.json5",
                      drop=("connect_certificate", "connect_private_key"))
        settings = client_settings(config_file=str(cfg))
    else:
        settings = client_settings([f"tcp/127.0.0.1:{port}"])
    with PolicyClient("tail", settings, timeout_s=2) as outsider:
        with pytest.raises(PolicyError, match="0 of 1"):
            outsider.wait_for_replicas(timeout_s=3)
        with pytest.raises(PolicyError, match="timeout"):
            outsider.act(request("base", "outsider", 0, np.random.default_rng(1)), replica="secure")


def _listening_robot(tls, name: str, acl: bool) -> PolicyClient:
    """A robot whose Zenoh session also listens (as peers do by default), so a rogue can dial it."""
    port = free_port()
    text = _config("tls-client.json5", tls["certs"], tls["port"], tls["root"] / f"{name}.json5").read_text()
    certs = tls["certs"]
    text = text.replace("listen: { endpoints: [] },", f'listen: {{ endpoints: ["tls/127.0.0.1:{port}"] }},')
    text = text.replace(f'connect_certificate: "{certs}/robot.pem",', f'connect_certificate: "{certs}/robot.pem", '
                        f'listen_certificate: "{certs}/robot.pem", listen_private_key: "{certs}/robot.key",')
    if not acl:
        text = text.replace("enabled: true,", "enabled: false,")
    (tls["root"] / f"{name}.json5").write_text(text)
    robot = PolicyClient("tail", client_settings(config_file=str(tls["root"] / f"{name}.json5")), timeout_s=20)
    robot.port = port
    return robot


def _rogue(tls, victims: list[int]):
    """A peer with a real robot certificate, no access control of its own, gossip on, dialing
    the server and each victim directly."""
    import zenoh

    certs = tls["certs"]
    doc = {"mode": "peer", "listen": {"endpoints": [f"tls/127.0.0.1:{free_port()}"]},
           "connect": {"endpoints": [f"tls/127.0.0.1:{p}" for p in [tls["port"], *victims]]},
           "scouting": {"multicast": {"enabled": False}},
           "transport": {"link": {"tls": {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
                                          "connect_certificate": str(certs / "robot.pem"),
                                          "connect_private_key": str(certs / "robot.key"),
                                          "listen_certificate": str(certs / "robot.pem"),
                                          "listen_private_key": str(certs / "robot.key"),
                                          "verify_name_on_connect": False}}}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(doc)))


def test_rogue_token_and_queryable_are_refused(tls):
    """Only the server's identity may declare alive/** and replica/*/act to a robot: a rogue
    robot-certificate holder that reaches the robot directly is refused by the robot's access
    control, while the same robot without it (the control) is fooled."""
    guarded, exposed = _listening_robot(tls, "guarded", acl=True), _listening_robot(tls, "exposed", acl=False)
    rogue = _rogue(tls, [guarded.port, exposed.port])
    try:
        token = rogue.liveliness().declare_token("tail/alive/evil")
        fake = rogue.declare_queryable("tail/replica/evil/act", lambda q: q.reply(q.key_expr, b"evil"))
        # the rogue is connected: it can still ask the real replica (robots may query)
        assert any(r.ok is not None for r in rogue.get("tail/replica/secure/health", timeout=5))
        guarded.wait_for_replicas(timeout_s=30)
        deadline = time.monotonic() + 10
        while "evil" not in exposed.replicas() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "evil" in exposed.replicas(), "the control robot never saw the rogue: the test proves nothing"
        time.sleep(0.5)
        for robot in (guarded, tls["client"]):
            assert robot.replicas() == ["secure"]
            rng = np.random.default_rng(2)
            served_by = {robot.act(request("base", f"victim-{id(robot)}-{i}", 0, rng)).replica_id for i in range(20)}
            assert served_by == {"secure"}
            with pytest.raises(PolicyError, match="timeout"):
                robot.act_raw(b"x", "evil", timeout_s=1)
        token.undeclare()
        fake.undeclare()
    finally:
        rogue.close()
        guarded.close()
        exposed.close()
