#!/usr/bin/env bash
# The continual experiment of results/learning/ on two cores: goal -> spatial -> object,
# 2 tasks a suite, 40 training demos a task, LoRA, FFT and ER, 10 epochs a stage, 10
# held-out episodes per task per evaluation. The three methods run as three background
# processes at one thread each; ER takes FFT's first stage (--share-first-stage: with
# nothing to replay, ER's first stage is FFT's). Then one invocation over all three
# finds every stage done and writes results.json, table.md and the plots.
#
#   setsid nohup results/learning/continual.sh OUT > OUT.log 2>&1 &
#
# Resumable: run it again with the same OUT; each method picks up after its last
# finished evaluation (OUT/<method>/progress.json).
set -euo pipefail
OUT=${1:?usage: continual.sh OUT_DIR}
TT=${TAIL_TRAIN:-.venv/bin/tail-train}
COMMON=(--suites goal,spatial,object --data data/learning --base results/learning/base.safetensors
        --out-dir "$OUT" --epochs 10 --eval-every 10 --eval-episodes 10 --workers 1 --fast-render
        --lr 3e-4 --adapter-lr 2e-3 --threads 1 --augment-geometry shift --val-demos 4 --no-progress)
mkdir -p "$OUT"
start=$(date +%s)
echo "start $(date -u +%FT%TZ)"
"$TT" continual --methods lora "${COMMON[@]}" --batch-size 8 --cache-mb 3000 >> "$OUT/log-lora.txt" 2>&1 & lora=$!
"$TT" continual --methods fft "${COMMON[@]}" --cache-mb 2000 >> "$OUT/log-fft.txt" 2>&1 & fft=$!
"$TT" continual --methods er "${COMMON[@]}" --cache-mb 2000 --share-first-stage >> "$OUT/log-er.txt" 2>&1 & er=$!
status=0
for pid in $lora $fft $er; do wait "$pid" || status=1; done
echo "methods done $(date -u +%FT%TZ) after $(( $(date +%s) - start )) s (status $status)"
[ "$status" = 0 ] || exit 1
"$TT" continual --methods lora,fft,er "${COMMON[@]}" --share-first-stage > "$OUT/log-report.txt" 2>&1
echo "done $(date -u +%FT%TZ): wall $(( $(date +%s) - start )) s"
