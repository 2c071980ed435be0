#!/usr/bin/env bash
# LoRA (the shipped adapter's kind and targets) on wide layouts of spatial 0-1 from base-r1, once it exists
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
while [ ! -s runs/looks2/base-r1/base.safetensors ]; do sleep 15; done
.venv/bin/tail-train adapt --base runs/looks2/base-r1/base.safetensors --suite spatial --method lora --data data/wide \
  --out-dir runs/looks2/a-r1 --epochs 6 --score-every 2 --batch-size 8 --adapter-lr 2e-3 --val-demos 10 --threads 1 \
  --cache-mb 3000 --augment-geometry crop --no-progress
