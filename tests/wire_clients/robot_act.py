"""Runs in a bare venv holding only the tail-client distribution: PolicyClient acts against a
running tail-serve. Usage: python -I robot_act.py ENDPOINT ADAPTER
(ENDPOINT: tail-serve's socket, unixsock-stream/<run dir>/<port>.sock)"""
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

from tail_client.client import PolicyClient
from tail_client.protocol import ActRequest
from tail_client.zenoh_config import client_settings


def main() -> None:
    endpoint, adapter = sys.argv[1], sys.argv[2]
    # nor tail-serve's own package: the client installs as tail_client alone
    absent = [m for m in ("torch", "mujoco", "libero", "robosuite", "h5py", "server") if importlib.util.find_spec(m)]
    assert not absent, f"the bare venv has {absent}"
    with PolicyClient("tail", client_settings([endpoint]), timeout_s=30) as client:
        client.wait_for_replicas(timeout_s=30)
        size = client.health()["image_size"]
        rng = np.random.default_rng(0)
        replies = []
        for step in range(3):
            images = rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8)
            state = rng.standard_normal(9).astype(np.float32)
            replies.append(client.act(ActRequest(adapter, "robot-0", step, images, state, "pick up the bowl",
                                                 reset=step == 0)))
    import tail_client
    package = Path(tail_client.__file__).parent
    print(json.dumps({"client_package": str(package), "modules": sorted(p.name for p in package.glob("*.py")),
                      "adapter_id": replies[-1].adapter_id,
                      "adapter_version": replies[-1].adapter_version, "steps": [r.step for r in replies],
                      "action": replies[-1].action.tolist()}))


if __name__ == "__main__":
    main()
