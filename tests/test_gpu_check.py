"""The GPU check (scripts/gpu-check.sh, tail-bench gpu) refuses without CUDA: one line on
stderr, a non-zero exit, nothing installed or written."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _has_gpu() -> bool:
    if not shutil.which("nvidia-smi"):
        return False
    listed = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True)
    return listed.returncode == 0 and listed.stdout.startswith("GPU ")


@pytest.mark.skipif(_has_gpu(), reason="this machine has a GPU: the check would run, not refuse")
def test_gpu_check_script_refuses_in_one_line_without_cuda():
    venv_before = (ROOT / ".venv-gpu").exists()
    done = subprocess.run(["bash", str(ROOT / "scripts" / "gpu-check.sh")], capture_output=True, text=True,
                          timeout=60, cwd=ROOT)
    assert done.returncode != 0 and done.stdout == ""
    assert len(done.stderr.strip().splitlines()) == 1 and "CUDA" in done.stderr
    assert (ROOT / ".venv-gpu").exists() == venv_before            # refused before making its venv


def test_tail_bench_gpu_refuses_in_one_line_without_cuda(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is here: tail-bench gpu would run")
    out = tmp_path / "gpu.json"
    done = subprocess.run([sys.executable, "-m", "bench.cli", "gpu", "--out", str(out)], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 3 and done.stdout == ""
    assert len(done.stderr.strip().splitlines()) == 1 and "no CUDA device" in done.stderr
    assert not out.exists()
