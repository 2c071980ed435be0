#!/usr/bin/env bash
# fft-f (every weight trained on wide layouts of spatial 0-1, from the shipped base) with the FutureHead:
# the next 16 actions predicted from each step's decoder output, L1 weight 5
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
.venv/bin/tail-train pretrain --suite spatial --data data/wide --init-base results/learning/base.safetensors \
  --set future_steps=16 --set future_weight=5 \
  --out-dir runs/looks2/fft-g --epochs 10 --batch-size 8 --lr 4e-4 --val-demos 10 --threads 1 --cache-mb 4000 \
  --augment-geometry crop --no-progress
.venv/bin/tail-train probe-layout --base runs/looks2/fft-g/base.safetensors --data data/wide --suite spatial --json > runs/looks2/probe-g.txt
