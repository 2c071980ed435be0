"""results/learning/check_continual.py: exit 0 on the committed continual results, 1 when a
requirement fails; runs from the project's venv without PYTHONPATH."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "results" / "learning" / "check_continual.py"
RESULTS = REPO / "results" / "learning" / "continual" / "results.json"


def _run(path: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, str(SCRIPT), str(path)], capture_output=True, text=True, env=env,
                          cwd="/", timeout=60)


def test_committed_results_pass():
    proc = _run(RESULTS)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "FAIL" not in proc.stdout and proc.stdout.count("PASS") == 6


def test_a_failed_requirement_exits_1(tmp_path):
    d = json.loads(RESULTS.read_text())
    d["methods"]["fft"]["bwt_mean"] = 0.1  # FFT no longer forgets
    d["methods"]["lora"]["replay_checks"] = []  # and no replay check was made
    bad = tmp_path / "results.json"
    bad.write_text(json.dumps(d))
    proc = _run(bad)
    assert proc.returncode == 1
    assert "FAIL  FFT mean BWT < 0" in proc.stdout and "FAIL  LoRA replay check: 0 re-runs" in proc.stdout
