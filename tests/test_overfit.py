"""The overfit check, on a tiny case CI can run: the small preset, trained by `tail-train` on
one real scripted demonstration, reproduces it closed-loop from the init state it came from.

If this fails, the model, the recipe or the train/serve path cannot learn even one
trajectory, and no amount of data or tuning will make a policy succeed
(results/learning/ABLATIONS.md has the full-size check: 40 demos per task).
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def test_one_demonstration_is_reproduced_closed_loop(tmp_path):
    from sim_client.env import TaskEnv
    from sim_client.episode import LocalPolicy, run_episode
    from sim_client.hdf5_io import read_demo
    from sim_client.suites import get_task

    run = dict(cwd=REPO, capture_output=True, text=True, timeout=900)
    demos = tmp_path / "demos"
    proc = subprocess.run([sys.executable, "-m", "sim_client.demos_cli", "generate", "--suite", "spatial",
                           "--tasks", "0", "--demos", "1", "--valid", "0", "--fast-render", "--out", str(demos)], **run)
    assert proc.returncode == 0, proc.stderr[-2000:]
    proc = subprocess.run([sys.executable, "-m", "trainer.cli", "pretrain", "--suite", "spatial", "--data", str(demos),
                           "--preset", "small", "--out", str(tmp_path / "base"), "--epochs", "60", "--batch-size", "4",
                           "--lr", "1e-3", "--val-demos", "0", "--no-augment", "--no-progress", "--threads", "2"], **run)
    assert proc.returncode == 0, proc.stderr[-2000:]
    errors = [line for line in proc.stderr.splitlines() if "|action error|" in line]
    assert errors, proc.stderr[-2000:]
    (demo_file,) = (demos / "spatial").glob("*.hdf5")
    init = read_demo(demo_file, 0, images=False).init_index
    policy = LocalPolicy.from_files(str(tmp_path / "base" / "base.safetensors"))
    with TaskEnv(get_task("spatial", 0), fast_render=True) as env:
        report = run_episode(env, policy, init, max_steps=220)
    assert report.success, f"{report.status} after {report.steps} steps; last epoch: {errors[-1]}"
