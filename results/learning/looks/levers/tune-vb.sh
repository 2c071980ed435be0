#!/usr/bin/env bash
# tuning check (run seed 1, never reported): a-vb in process on wide layouts, then the follow fit
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
A=${1:-runs/looks2/a-vb/spatial.safetensors}; B=${2:-runs/looks2/base-vb/base.safetensors}; OUT=${3:-runs/looks2/tune-vb}
mkdir -p $OUT
.venv/bin/tail-sim run --suite spatial --tasks 0,1 --local-base $B --local-adapter $A --placements wide --seed 1 \
  --episodes ${EPISODES:-6} --workers 2 --fast-render --no-mcap --summary $OUT/wide-seed1.json > $OUT/wide-seed1.txt 2> $OUT/wide-seed1.log
cat $OUT/wide-seed1.txt
.venv/bin/tail-sim follow $OUT/wide-seed1.json > $OUT/follow-wide-seed1.txt
cat $OUT/follow-wide-seed1.txt
