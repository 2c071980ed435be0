#!/usr/bin/env bash
# the image tower of base-r1 taught on single frames of spatial 2, 3, 5, 6 (wide layouts) where the hand will grasp
# and release, 3000 steps of 64 frames; then the layout probe on spatial 0-1
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
.venv/bin/tail-train pretrain-vision --init-base runs/looks2/base-r1/base.safetensors --set waypoint_weight=2 --suite spatial --data data/wide-pre-b \
  --out-dir runs/looks2/base-v --steps 3000 --eval-every 250 --val-demos 4 --threads 2 --cache-mb 4000
.venv/bin/tail-train probe-layout --base runs/looks2/base-v/base.safetensors --data data/wide --suite spatial --json > runs/looks2/probe-v.txt
