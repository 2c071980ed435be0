#!/usr/bin/env bash
# Serve BASE with the adapters in ADAPTERS over Zenoh (tail-serve) and run the LIBERO episodes
# through tail-sim, as a user would: held-out init states 40-49 plus sampled placements, with
# the fast and the stock renderer; the training init states as the overfit check.
#   [SUITE=spatial] [SEED=0] [WORKERS=2] results/learning/evaluate.sh BASE ADAPTERS OUT [TASKS] [EPISODES]
# (the adapter asked for is the suite's: ADAPTERS/<suite>.safetensors)
set -euo pipefail
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
BASE=$1; ADAPTERS=$2; OUT=$3; TASKS=${4:-0,1}; EPISODES=${5:-10}
PORT=${PORT:-7461}; NS=learn$$; SUITE=${SUITE:-spatial}; SEED=${SEED:-0}
mkdir -p "$OUT"
.venv/bin/tail-serve --base "$BASE" --adapters "$ADAPTERS" --port "$PORT" --namespace "$NS" > "$OUT/serve.log" 2>&1 &
SERVE=$!
trap 'kill -TERM $SERVE; wait $SERVE || true' EXIT
run() {  # name, extra tail-sim arguments...
  local name=$1; shift
  .venv/bin/tail-sim run --suite "$SUITE" --tasks "$TASKS" --adapter "$SUITE" --namespace "$NS" \
    --port "$PORT" --server-wait 120 --workers "${WORKERS:-2}" --mcap-dir "$OUT/$name" \
    --summary "$OUT/$name.json" "$@" > "$OUT/$name.txt" 2> "$OUT/$name.log" || true
  cat "$OUT/$name.txt"
}
for what in ${RUNS:-train-fast held-out-fast sampled-fast held-out-stock sampled-stock}; do
  placements=${what%-*}; renderer=${what##*-}
  extra=(); [ "$renderer" = fast ] && extra+=(--fast-render)
  run "$what" --placements "$placements" --episodes "$EPISODES" --seed "$SEED" "${extra[@]}"
done
