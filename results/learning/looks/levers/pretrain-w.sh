#!/usr/bin/env bash
# base-r1 pretrained 3 more epochs on wide layouts of spatial 2, 3, 5, 6 with the WaypointHead as well
# (weight 2; base-r2 is the same 3 epochs without it), then the layout probe
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
out=runs/looks2/base-w
.venv/bin/tail-train pretrain --suite spatial --data data/wide-pre-b --init-base runs/looks2/base-r1/base.safetensors \
  --set waypoint_weight=2 --out-dir $out --epochs 3 --batch-size 8 --lr 4e-4 --val-demos 4 --threads 1 --cache-mb 4000 \
  --augment-geometry crop --no-progress
.venv/bin/tail-train probe-layout --base $out/base.safetensors --data data/wide --suite spatial --json > runs/looks2/probe-w.txt
