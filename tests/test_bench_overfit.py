"""tail-bench overfit on a tiny case: real demonstrations recorded by tail-demos, a real
tail-train adapt from the shipped base, real LIBERO episodes from the demos' own init states."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parent.parent


def test_overfit_benchmark_trains_and_replays_its_own_init_states(tmp_path):
    res = subprocess.run([sys.executable, "-m", "bench.cli", "overfit", "--suite", "spatial", "--task", "0",
                          "--demos", "1", "--epochs", "1", "--max-steps", "3", "--episode-steps", "12",
                          "--threads", "1", "--work-dir", str(tmp_path), "--json"],
                         capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:] + (tmp_path / "overfit.log").read_text()[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    [demo_file] = (tmp_path / "data" / "spatial").glob("*_demo.hdf5")
    with h5py.File(demo_file, "r") as f:
        train = [k.decode() for k in f["mask/train"][()]]
        inits = [int(f["data"][k].attrs["init_index"]) for k in train]
    assert [e["init"] for e in out["episodes"]] == inits and len(inits) == 1
    assert out["success"]["episodes"] == 1 and len(out["success"]["ci95"]) == 2
    assert all(e["steps"] <= 12 for e in out["episodes"])
    assert (tmp_path / "adapters" / "spatial.safetensors").is_file() and len(out["val_action_error"]) == 7
