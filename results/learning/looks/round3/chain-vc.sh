#!/usr/bin/env bash
# base-v + 3 BC epochs with no state dropout (base-vc: the release's cues, gripper width and hand height, are in
# the state that base-vb and its adapters lost for half their items), its layout probe, then one LoRA run of 24
# epochs on wide layouts of spatial 0-1 (a-vc), a snapshot every 4 epochs
set -euo pipefail
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
[ -f runs/looks3/base-vc/base.safetensors ] || .venv/bin/tail-train pretrain --suite spatial --data data/wide-pre-b \
  --init-base runs/looks2/base-v/base.safetensors --set state_dropout=0 --out-dir runs/looks3/base-vc --epochs 3 \
  --batch-size 8 --lr 4e-4 --val-demos 4 --threads 2 --cache-mb 4000 --augment-geometry crop --no-progress
[ -s runs/looks3/probe-vc.txt ] || .venv/bin/tail-train probe-layout --base runs/looks3/base-vc/base.safetensors --data data/wide --suite spatial --json > runs/looks3/probe-vc.txt
.venv/bin/tail-train adapt --base runs/looks3/base-vc/base.safetensors --suite spatial --method lora --data data/wide \
  --out-dir runs/looks3/a-vc --epochs 24 --save-every 4 --score-every 4 --batch-size 8 --adapter-lr 2e-3 --val-demos 10 \
  --threads 2 --cache-mb 3000 --augment-geometry none --no-progress
