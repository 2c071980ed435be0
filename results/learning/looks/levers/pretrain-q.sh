#!/usr/bin/env bash
# the shipped base pretrained on wide layouts of spatial 2, 3, 5, 6 with the FutureHead (next 16 actions, L1 weight 5),
# 3-epoch chunks, the layout probe after each
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
prev=results/learning/base.safetensors; extra=(--set future_steps=16 --set future_weight=5)
for c in 1 2 3; do
  out=runs/looks2/base-q$c
  if [ ! -f $out/base.safetensors ]; then
    .venv/bin/tail-train pretrain --suite spatial --data data/wide-pre-b --init-base $prev "${extra[@]}" \
      --out-dir $out --epochs 3 --batch-size 8 --lr 4e-4 --val-demos 4 --threads 1 --cache-mb 4000 \
      --augment-geometry crop --no-progress
  fi
  .venv/bin/tail-train probe-layout --base $out/base.safetensors --data data/wide --suite spatial --json > runs/looks2/probe-q$c.txt
  prev=$out/base.safetensors; extra=()
done
