#!/usr/bin/env bash
# tuning check (run seed 1, never reported): ADAPTER on BASE in process, wide (scale 2) and the benchmark's sampler,
# EPISODES per task each, then the follow fits
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
A=$1; B=$2; OUT=$3; mkdir -p $OUT
for w in wide sampled; do
  .venv/bin/tail-sim run --suite spatial --tasks 0,1 --local-base $B --local-adapter $A --placements $w --seed 1 \
    --episodes ${EPISODES:-8} --workers 2 --fast-render --no-mcap --summary $OUT/$w-seed1.json > $OUT/$w-seed1.txt 2> $OUT/$w-seed1.log
  tail -3 $OUT/$w-seed1.txt
  .venv/bin/tail-sim follow $OUT/$w-seed1.json > $OUT/follow-$w-seed1.txt || true
done
