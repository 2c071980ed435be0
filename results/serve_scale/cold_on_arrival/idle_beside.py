"""The 1-client latency-only bench with and without an idle `--naive` tail-serve beside it
(as the full bench has during its 1-client figure), 4 runs each, alternating.

    .venv/bin/python results/serve_scale/cold_on_arrival/idle_beside.py [work dir]
"""
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from server.testkit import ServerProcess, make_adapter_files, make_base  # noqa: E402
from tail_client.zenoh_config import free_port  # noqa: E402


def latency_p50() -> float:
    out = subprocess.run([sys.executable, "-m", "bench.cli", "serve", "--preset", "small", "--only", "latency",
                          "--json"], cwd=ROOT, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["p50_ms"]


def main() -> None:
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/tail-idle-beside")
    root.mkdir(exist_ok=True)
    folder = root / "adapters"
    if not folder.exists():
        folder.mkdir()
        model, fp = make_base(root / "base.safetensors", "small")
        make_adapter_files(folder, model, fp, 8)
    res = {"alone": [], "idle naive beside": []}
    for _ in range(4):
        res["alone"].append(latency_p50())
        idle = ServerProcess(root / "base.safetensors", folder, free_port(), root / "naive.log", extra=["--naive"],
                             namespace="idle").start()
        time.sleep(6)   # started and idle
        res["idle naive beside"].append(latency_p50())
        idle.stop()
    print(json.dumps(res))


if __name__ == "__main__":
    main()
