#!/usr/bin/env bash
# the report (PLAN.md): ADAPTER on BASE served by tail-serve, fast renderer; run seed 11 wide (scale 2) and the
# benchmark's sampler, 20 per task; held-out init states 40-49; then the follow fits
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
A=$1; B=$2; OUT=$3
mkdir -p $OUT/adapters; cp $A $OUT/adapters/spatial.safetensors
RUNS="wide-fast sampled-fast" SEED=11 PORT=7471 results/learning/evaluate.sh $B $OUT/adapters $OUT 0,1 20
RUNS="held-out-fast" SEED=0 PORT=7472 results/learning/evaluate.sh $B $OUT/adapters $OUT 0,1 10
for w in wide sampled; do .venv/bin/tail-sim follow $OUT/$w-fast.json > $OUT/follow-$w.txt; .venv/bin/tail-sim follow $OUT/$w-fast.json --json | tail -1 > $OUT/follow-$w.json; done
