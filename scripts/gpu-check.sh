#!/usr/bin/env bash
# The GPU check: on a CUDA machine, a venv with a CUDA build of torch and this project, then
# `tail-bench gpu` (bench/gpu.py), all in about 8 minutes, writing one JSON under results/gpu/.
# On a machine without CUDA it refuses in one line (exit 3) before installing anything.
#   scripts/gpu-check.sh                    torch from TAIL_TORCH_INDEX (default: PyTorch's cu128 wheels)
#   TAIL_WHEELS=DIR scripts/gpu-check.sh    no network: every wheel from DIR (pip --no-index --find-links)
# A Python that already has a CUDA torch (a GPU image's python3; PYTHON=...) is reused through
# --system-site-packages, so its torch is not downloaded again.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi -L 2>/dev/null | grep -q '^GPU '; then
  echo "gpu-check: no CUDA device here (nvidia-smi lists no GPU); run it on a CUDA machine" >&2
  exit 3
fi
start=$(date +%s)
PY=${PYTHON:-python3}
VENV=${TAIL_GPU_VENV:-.venv-gpu}
has_cuda_torch() { "$1" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; }
if [ ! -x "$VENV/bin/python" ]; then
  if has_cuda_torch "$PY"; then "$PY" -m venv --system-site-packages "$VENV"; else "$PY" -m venv "$VENV"; fi
fi
pip() { "$VENV/bin/python" -m pip -q --disable-pip-version-check "$@"; }
from=()
[ -n "${TAIL_WHEELS:-}" ] && from=(--no-index --find-links "$TAIL_WHEELS")
if ! has_cuda_torch "$VENV/bin/python"; then
  if [ -n "${TAIL_WHEELS:-}" ]; then pip install "${from[@]}" "torch>=2.9,<=2.14.1"
  else pip install "torch==2.13.0" --index-url "${TAIL_TORCH_INDEX:-https://download.pytorch.org/whl/cu128}"; fi
fi
# the project and its pins, except constraints.txt's CPU torch (the CUDA one stays)
grep -v '^torch==' constraints.txt > "$VENV/constraints-gpu.txt"
pip install "${from[@]}" -c "$VENV/constraints-gpu.txt" -e .
installed=$(( $(date +%s) - start ))
budget=$(( 450 - installed ))
[ "$budget" -lt 240 ] && budget=240   # a slow install still leaves the parts their minimum
echo "gpu-check: installed in ${installed} s; measuring for at most ${budget} s" >&2
mkdir -p results/gpu
exec "$VENV/bin/python" -m bench.gpu --budget-s "$budget" \
  --out "results/gpu/gpu-check-$(date -u +%Y%m%dT%H%M%SZ).json"
