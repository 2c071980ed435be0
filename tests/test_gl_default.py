"""tail-sim renders headless without MUJOCO_GL set: the package defaults it to EGL before
MuJoCo is imported (on a fresh machine nothing else sets it, and GLFW then fails to load GL)."""
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "results" / "learning" / "base.safetensors"


def test_tail_sim_runs_without_mujoco_gl(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["OMP_NUM_THREADS"] = "1"
    summary = tmp_path / "summary.json"
    proc = subprocess.run([sys.executable, "-m", "sim_client.cli", "run", "--suite", "spatial", "--tasks", "0",
                           "--episodes", "1", "--episode-steps", "3", "--local-base", str(BASE), "--fast-render",
                           "--workers", "1", "--summary", str(summary), "--mcap-dir", str(tmp_path / "mcap")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    report = json.loads(summary.read_text())
    statuses = [e["status"] for e in report["episodes"]]
    assert statuses == ["policy_failure"] or statuses == ["success"], (statuses, proc.stdout[-2000:], proc.stderr[-2000:])


def test_robosuite_private_macro_notice_is_silenced_and_its_other_warnings_are_not():
    code = ("import sim_client, robosuite\n"
            "from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER as log\n"
            "log.warning('a robosuite warning that matters')\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "private macro file" not in proc.stderr and "setup_macros.py" not in proc.stderr, proc.stderr
    assert "a robosuite warning that matters" in proc.stderr
