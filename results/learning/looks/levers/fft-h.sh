#!/usr/bin/env bash
# fft-g with state dropout: half the items see no state (the mean state on every step of their window)

set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
.venv/bin/tail-train pretrain --suite spatial --data data/wide --init-base results/learning/base.safetensors \
  --set future_steps=16 --set future_weight=5 --set state_dropout=0.5 \
  --out-dir runs/looks2/fft-h --epochs 10 --batch-size 8 --lr 4e-4 --val-demos 10 --threads 1 --cache-mb 4000 \
  --augment-geometry crop --no-progress
.venv/bin/tail-train probe-layout --base runs/looks2/fft-h/base.safetensors --data data/wide --suite spatial --json > runs/looks2/probe-h.txt
