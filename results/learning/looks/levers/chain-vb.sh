#!/usr/bin/env bash
# after base-v: 3 epochs of behaviour cloning on spatial 2, 3, 5, 6 (wide) so the fusion and decoder read the new
# image features (base-vb), its layout probe, then LoRA on wide layouts of spatial 0-1 (a-vb)
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
while [ ! -s runs/looks2/probe-v.txt ]; do sleep 10; done
[ -f runs/looks2/base-vb/base.safetensors ] || .venv/bin/tail-train pretrain --suite spatial --data data/wide-pre-b \
  --init-base runs/looks2/base-v/base.safetensors --out-dir runs/looks2/base-vb --epochs 3 --batch-size 8 --lr 4e-4 \
  --val-demos 4 --threads 2 --cache-mb 4000 --augment-geometry crop --no-progress
.venv/bin/tail-train probe-layout --base runs/looks2/base-vb/base.safetensors --data data/wide --suite spatial --json > runs/looks2/probe-vb.txt
.venv/bin/tail-train adapt --base runs/looks2/base-vb/base.safetensors --suite spatial --method lora --data data/wide \
  --out-dir runs/looks2/a-vb --epochs 6 --score-every 2 --batch-size 8 --adapter-lr 2e-3 --val-demos 10 --threads 2 \
  --cache-mb 3000 --augment-geometry crop --no-progress
