"""Two tail-serve replicas behind one Zenoh router share the load instead of duplicating it."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

from bench.testkit import ServerProcess, make_adapter, make_base
from tail_client.client import PolicyClient
from tail_client.zenoh_config import client_settings, local_endpoint
from tests.server_fixtures import request, start_router

pytestmark = pytest.mark.slow


def _served(client) -> dict[str, int]:
    return {rid: client.health(rid)["served"] for rid in ("r1", "r2")}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    root = tmp_path_factory.mktemp("replicas")
    folder = root / "adapters"
    folder.mkdir()
    model, fp = make_base(root / "base.safetensors")
    make_adapter(folder / "a.safetensors", model, fp, "lora", seed=1)
    router, router_port = start_router(root / "router.log")
    config = root / "replica.json5"
    config.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [local_endpoint(router_port)]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    replicas = [ServerProcess(root / "base.safetensors", folder, 0, root / f"{rid}.log", replica_id=rid,
                              extra=["--zenoh-config", str(config), "--threads", "1", *extra]).start()
                for rid, extra in (("r1", []), ("r2", ["--log-json"]))]
    client = PolicyClient("tail", client_settings([local_endpoint(router_port)]), timeout_s=20)
    try:
        client.wait_for_replicas(2, timeout_s=90)
        yield {"client": client, "replicas": replicas}
    finally:
        client.close()
        for r in replicas:
            r.stop()
        router.terminate()
        router.wait(timeout=10)
        router.log.close()


def test_replicas_share_the_load_and_survive_one_leaving(cluster):
    client, rng = cluster["client"], np.random.default_rng(0)
    served_by: dict[str, set[str]] = {}
    for i in range(16):
        for step in range(2):
            reply = client.act(request("a", f"ep{i}", step, rng))
            served_by.setdefault(f"ep{i}", set()).add(reply.replica_id)
    assert all(len(r) == 1 for r in served_by.values()), "a session must stay on one replica"
    # a replica counts a batch as served just after sending its replies, so a health query
    # can overtake the count of the reply the client already has: wait for the counts
    counts, deadline = _served(client), time.monotonic() + 30
    while sum(counts.values()) < 32 and time.monotonic() < deadline:
        time.sleep(0.05)
        counts = _served(client)
    assert counts["r1"] > 0 and counts["r2"] > 0, counts
    assert counts["r1"] + counts["r2"] == 32, f"replicas duplicated (> 32) or lost (< 32) work: {counts}"

    # one replica leaves (SIGTERM): its liveliness token goes, new episodes go to the other
    assert cluster["replicas"][0].stop(timeout_s=60) == 0
    deadline = time.monotonic() + 30
    while client.replicas() != ["r2"] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert client.replicas() == ["r2"]
    assert {client.act(request("a", f"late{i}", 0, rng)).replica_id for i in range(4)} == {"r2"}
    log_lines = cluster["replicas"][1].log().splitlines()   # --log-json; stderr warnings may interleave
    lines = [json.loads(line) for line in log_lines if line.startswith("{")]
    loaded = [e for e in lines if e.get("event") == "loaded"]
    assert loaded and loaded[0]["adapter_id"] == "a" and loaded[0]["replica_id"] == "r2"
