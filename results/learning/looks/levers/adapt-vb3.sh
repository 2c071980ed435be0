#!/usr/bin/env bash
# a-vb trained 8 more epochs at 2e-3 with no warp in the augmentation, a snapshot every 2 epochs
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
.venv/bin/tail-train adapt --base runs/looks2/base-vb/base.safetensors --suite spatial --method lora --data data/wide \
  --init-from runs/looks2/a-vb/spatial.safetensors --out-dir runs/looks2/a-vb3 --epochs 8 --score-every 2 --batch-size 8 \
  --adapter-lr 2e-3 --save-every 2 --val-demos 10 --threads 1 --cache-mb 3000 --augment-geometry none --no-progress
