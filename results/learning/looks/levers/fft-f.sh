#!/usr/bin/env bash
# diagnostic: every weight trained (towers too) on wide layouts of spatial 0-1 themselves, from the shipped base
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
.venv/bin/tail-train pretrain --suite spatial --data data/wide --init-base results/learning/base.safetensors \
  --out-dir runs/looks2/fft-f --epochs 10 --batch-size 8 --lr 4e-4 --val-demos 10 --threads 1 --cache-mb 4000 \
  --augment-geometry crop --no-progress
.venv/bin/tail-train probe-layout --base runs/looks2/fft-f/base.safetensors --data data/wide --suite spatial --json > runs/looks2/probe-f.txt
