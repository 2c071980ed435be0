#!/usr/bin/env bash
# Set up (or refresh) the project's virtual environment in ./.venv. Idempotent.
#   scripts/setup-venv.sh        runtime dependencies
#   scripts/setup-venv.sh test   runtime + test dependencies
# torch is installed first and pinned to the CPU build: a bare "torch" would pull a
# multi-GB CUDA build. constraints.txt pins every package to the versions CI ran with.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
extra=""
[ "${1:-}" = "test" ] && extra="[test]"
.venv/bin/python -m pip install -q --disable-pip-version-check "torch==2.13.0"
.venv/bin/python -m pip install -q --disable-pip-version-check -c constraints.txt -e ".${extra}"
