#!/usr/bin/env bash
# a-vd: LoRA on base-vc whose image-tower weights first learn, on single frames of spatial 0-1 (wide), where the
# hand will grasp and release (--vision-steps 2000), then the 24 behaviour-cloning epochs of a-vc
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
.venv/bin/tail-train adapt --base runs/looks3/base-vc/base.safetensors --suite spatial --method lora --data data/wide \
  --out-dir runs/looks3/a-vd --vision-steps 2000 --epochs 24 --save-every 4 --score-every 4 --batch-size 8 \
  --adapter-lr 2e-3 --val-demos 10 --threads 2 --cache-mb 3000 --augment-geometry none --no-progress
