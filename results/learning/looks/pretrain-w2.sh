#!/usr/bin/env bash
# base-w1 + 6 more epochs on wide layouts of spatial 2-3 (9 in all), then the layout probe on spatial 0-1
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
.venv/bin/tail-train pretrain --suite spatial --data data/wide-pre-a --init-base runs/looks/base-w1/base.safetensors \
  --out-dir runs/looks/base-w2 --epochs 6 --batch-size 8 --lr 4e-4 --val-demos 4 --threads 1 --cache-mb 3000 \
  --augment-geometry crop --no-progress
.venv/bin/tail-train probe-layout --base runs/looks/base-w2/base.safetensors --data data/wide --suite spatial --json \
  > runs/looks/probe-w2.txt
