"""tail-sim: episode runner back ends, the run CLI and its fault handling.

The server tests start the real `tail-serve` on a free loopback port (multicast scouting
off) with a small random base and an adapter file made here, and run real LIBERO episodes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
TAIL_SIM = [sys.executable, "-m", "sim_client.cli"]


def _small_model(seed: int = 0):
    import torch

    from policy.config import preset
    from policy.model import TAILPolicy

    torch.manual_seed(seed)
    return TAILPolicy(preset("small")).eval()


def test_local_policy_keeps_the_server_window_and_acts_with_the_top_mode():
    import torch

    from sim_client.episode import LocalPolicy

    model = _small_model()
    policy = LocalPolicy(model)
    instruction = "put the black bowl on the plate"
    policy.start_episode("s", instruction)
    rng = np.random.default_rng(0)
    frames = [(rng.integers(0, 255, (2, 128, 128, 3), dtype=np.uint8),
               rng.normal(size=9).astype(np.float32)) for _ in range(11)]
    actions = [policy.act(i, im, st).action for i, (im, st) in enumerate(frames)]
    assert len(policy._window) == model.cfg.context == 8
    # the same action from one batched forward over the last 8 frames
    with torch.inference_mode():
        last = frames[-8:]
        images = torch.stack([torch.from_numpy(im).permute(0, 3, 1, 2).float() / 255 for im, _ in last])[None]
        state = torch.stack([torch.from_numpy(st) for _, st in last])[None]
        task = model.encode_task(model.tokenize([instruction]))
        dist = model.decode(model.encode_steps(images, state, task))
        expected = model.act_from(dist)[0].numpy()
    np.testing.assert_allclose(actions[-1], expected, atol=1e-5)
    # deterministic: a fresh episode with the same frames gives the same actions
    policy.start_episode("s2", instruction)
    again = [policy.act(i, im, st).action for i, (im, st) in enumerate(frames)]
    np.testing.assert_array_equal(np.stack(actions), np.stack(again))


def test_run_without_server_fails_fast_with_a_clear_message(tmp_path):
    from server.zenoh_config import free_port

    port = free_port()
    start = time.monotonic()
    proc = subprocess.run(TAIL_SIM + ["run", "--suite", "spatial", "--tasks", "0", "--episodes", "1",
                                      "--connect", f"tcp/127.0.0.1:{port}", "--server-wait", "1.5",
                                      "--mcap-dir", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    elapsed = time.monotonic() - start
    assert proc.returncode == 3, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("tail-sim run: no tail-serve reachable") and "is tail-serve running?" in last
    assert "Traceback" not in proc.stderr
    assert elapsed < 60
    assert not list(tmp_path.glob("*.mcap"))


@pytest.mark.parametrize("argv, message", [
    (["run", "--suite", "nope"], "unknown suite"),
    (["run", "--suite", "spatial", "--tasks", "9"], "has tasks 0-7"),
    (["run", "--suite", "spatial", "--episodes", "0"], "--episodes"),
    (["run", "--suite", "spatial", "--zenoh-config", "/no/such.json5"], "does not exist"),
])
def test_run_rejects_bad_input_in_one_line(argv, message, capsys):
    from sim_client import cli

    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
