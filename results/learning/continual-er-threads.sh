#!/usr/bin/env bash
# Beside continual.sh (same OUT): at ER's last stage boundary (stage 2 recorded), stop ER and
# resume it with 2 threads and 2 evaluation workers, so that it uses both cores once LoRA and
# FFT finish; after continual.sh exits, write the report over all three methods.
cd /work/main
OUT=runs/learning/cl2h
n() { python3 -c "import json;print(len(json.load(open('$OUT/er/progress.json'))['history']))" 2>/dev/null || echo 0; }
while [ "$(n)" -lt 2 ]; do sleep 5; done
pid=$(pgrep -f "tail-train continual --methods er --suites")
echo "$(date -u +%FT%TZ) ER stage 2 recorded; stopping pid $pid"
pkill -P "$pid"; kill "$pid"; sleep 3; pkill -9 -P "$pid" 2>/dev/null; kill -9 "$pid" 2>/dev/null
COMMON=(--suites goal,spatial,object --data data/learning --base results/learning/base.safetensors
        --out-dir "$OUT" --epochs 10 --eval-every 10 --eval-episodes 10 --workers 1 --fast-render
        --lr 3e-4 --adapter-lr 2e-3 --threads 1 --augment-geometry shift --val-demos 4 --no-progress)
echo "$(date -u +%FT%TZ) ER resumed with --threads 2 --workers 2" | tee -a $OUT/log-er.txt
OMP_WAIT_POLICY=PASSIVE .venv/bin/tail-train continual --methods er "${COMMON[@]}" --cache-mb 2000 --share-first-stage \
  --threads 2 --workers 2 >> $OUT/log-er.txt 2>&1
echo "$(date -u +%FT%TZ) ER done rc=$?"
while pgrep -f "continual.sh runs/learning/cl2h" > /dev/null; do sleep 5; done
.venv/bin/tail-train continual --methods lora,fft,er "${COMMON[@]}" --share-first-stage > $OUT/log-report.txt 2>&1
echo "$(date -u +%FT%TZ) report rc=$?"
