"""Hostile requests against a real tail-serve process: every one answered, the server still right afterwards."""
from __future__ import annotations

import numpy as np
import pytest

from bench import fuzz_cases
from bench.testkit import ServerProcess, make_adapter, make_base
from tail_client.client import PolicyClient, PolicyError
from tail_client.zenoh_config import client_settings, free_port, local_endpoint

pytestmark = pytest.mark.slow
CASES = 2500


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    (root / "adapters").mkdir()
    model, fp = make_base(root / "base.safetensors")
    make_adapter(root / "adapters" / "a.safetensors", model, fp, "lora")
    port = free_port()
    proc = ServerProcess(root / "base.safetensors", root / "adapters", port, root / "serve.log",
                         replica_id="fz").start()
    client = PolicyClient("tail", client_settings([local_endpoint(port)]), timeout_s=20)
    try:
        client.wait_for_replicas(timeout_s=60)
    except PolicyError:
        proc.stop()
        pytest.fail("server did not come up: " + proc.log()[-2000:])
    yield {"client": client, "proc": proc, "size": model.cfg.image_size, "endpoint": local_endpoint(port)}
    client.close()
    assert proc.stop() == 0, proc.log()[-2000:]


def test_generator_is_seeded_and_holds_every_named_case():
    a = list(fuzz_cases.cases(7, 200, 32, ("base", "a")))
    b = list(fuzz_cases.cases(7, 200, 32, ("base", "a")))
    assert a == b and len(a) == 200
    kinds = {k for k, _ in a}
    for named in ("int_5000_digits", "json_depth_30000", "shape_0_1e30", "shape_0_2e62_2e62", "state_1e25"):
        assert named in kinds


def test_fuzzed_requests_are_all_answered_and_the_server_stays_right(server):
    client, proc, size = server["client"], server["proc"], server["size"]
    before = [client.act(fuzz_cases.probe_request(size, a, f"probe-{a}")).action for a in ("base", "a")]
    tally = fuzz_cases.run(client, "fz", fuzz_cases.cases(13, CASES, size, ("base", "a")), timeout_s=20)
    print(f"\nfuzz: {tally.as_dict()}")
    assert tally.sent == CASES and tally.answered == CASES, tally.as_dict()
    assert tally.unanswered == tally.undecodable == tally.non_finite_actions == 0
    assert tally.actions > 100 and tally.errors["bad_request"] > 100   # both paths exercised
    assert "internal" not in tally.errors, tally.as_dict()              # no request met a server bug
    outcome = {k: set(v) for k, v in tally.by_kind.items()}
    for named in ("int_5000_digits", "json_depth_30000", "json_depth_in_fields", "shape_0_1e30",
                  "shape_0_2e62_2e62", "shape_0_8x4M", "message_over_cap", "header_length_lies",
                  "instruction_surrogate", "session_surrogate"):
        assert outcome[named] == {"bad_request"}, (named, outcome[named])
    assert outcome["state_1e25"] == {"non_finite_action"}
    assert proc.proc.poll() is None, proc.log()[-2000:]
    health = client.health("fz")
    assert health["status"] == "ok" and health["served"] >= tally.actions
    after = [client.act(fuzz_cases.probe_request(size, a, f"probe-{a}")).action for a in ("base", "a")]
    for x, y in zip(before, after):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-6)
    assert "Traceback" not in proc.log(), proc.log()[-3000:]


def test_rogue_peer_on_loopback_takes_no_session(server):
    """A peer that dials the server with Zenoh's default config (gossip on, listening) and
    declares a fake replica: default-config clients never see it (they learn of no peer)."""
    import json
    import time

    import zenoh

    endpoint = server["endpoint"]
    rogue = zenoh.open(zenoh.Config.from_json5(json.dumps(
        {"mode": "peer", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}})))
    try:
        token = rogue.liveliness().declare_token("tail/alive/evil")
        fake = rogue.declare_queryable("tail/replica/evil/act", lambda q: q.reply(q.key_expr, b"evil"))
        assert any(r.ok is not None for r in rogue.get("tail/replica/fz/health", timeout=5))   # it is connected
        with PolicyClient("tail", client_settings([endpoint]), timeout_s=20) as victim:
            victim.wait_for_replicas(timeout_s=30)
            time.sleep(2.0)
            assert victim.replicas() == ["fz"]
            served = [victim.act(fuzz_cases.probe_request(server["size"], "base", f"v{i}")).replica_id for i in range(30)]
            assert served == ["fz"] * 30
        token.undeclare()
        fake.undeclare()
    finally:
        rogue.close()
