#!/usr/bin/env bash
# a-vb3 trained 10 more epochs at 1e-3, no warp in the augmentation (24 in all), a snapshot every 2 epochs
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
.venv/bin/tail-train adapt --base runs/looks2/base-vb/base.safetensors --suite spatial --method lora --data data/wide \
  --init-from runs/looks2/a-vb3/spatial.safetensors --out-dir runs/looks2/a-vb5 --epochs 10 --save-every 2 --score-every 2 --batch-size 8 \
  --adapter-lr 1e-3 --val-demos 10 --threads 2 --cache-mb 3000 --augment-geometry none --no-progress
