#!/usr/bin/env bash
# The fleet-scale bench before and after the adapter load queue, alternated in one sitting.
#
#   results/serve_scale/alternate.sh [N] [BEFORE] [AFTER] [OUT]
#
#   N       runs of each, before_1 after_1 before_2 after_2 ... (5)
#   BEFORE  the commit to compare with (the one before the load queue: BEFORE_DEFAULT below)
#   AFTER   the commit measured against it (HEAD when the script starts)
#   OUT     where each run's JSON goes (results/serve_scale/alternate/<UTC time>)
#
# Each run is `tail-bench serve --scale --preset small --json` run as `python -m bench.cli` in a
# git worktree of its commit, with this checkout's venv: the worktree's own folder comes first
# on sys.path (the editable install's finder is asked last), and bench.testkit starts each
# tail-serve from the worktree it was imported from. The JSON (the last stdout line) goes to
# OUT/<before|after>_<k>.json, stderr to OUT/<before|after>_<k>.log; then alternate_summary.py
# prints every run and exits non-zero if an "after" run misses the bar. Run it on a quiet
# machine: nothing else busy (each run takes 3-5 minutes and writes ~1 GB in a temporary folder).
set -euo pipefail

BEFORE_DEFAULT=2872c847f606d478dc40a7525673e1f3c6bed3a2   # the parent of the load queue (8643b3d)
N=${1:-5}
REPO=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
BEFORE=$(git -C "$REPO" rev-parse "${2:-$BEFORE_DEFAULT}")
AFTER=$(git -C "$REPO" rev-parse "${3:-HEAD}")
OUT=${4:-$REPO/results/serve_scale/alternate/$(date -u +%Y%m%dT%H%M%SZ)}
PYTHON=$REPO/.venv/bin/python
[[ -x $PYTHON ]] || { echo "alternate.sh: no $PYTHON (scripts/setup-venv.sh makes it)" >&2; exit 2; }
[[ $N =~ ^[1-9][0-9]*$ ]] || { echo "alternate.sh: N must be a positive integer, got '$N'" >&2; exit 2; }

TREES=$(mktemp -d /tmp/tail-alternate-XXXXXX)
cleanup() {
  for tree in "$TREES"/before "$TREES"/after; do
    [[ -d $tree ]] && git -C "$REPO" worktree remove --force "$tree" >/dev/null 2>&1 || true
  done
  rm -rf "$TREES"
}
trap cleanup EXIT
git -C "$REPO" worktree add --quiet --detach "$TREES/before" "$BEFORE" >/dev/null
git -C "$REPO" worktree add --quiet --detach "$TREES/after" "$AFTER" >/dev/null
mkdir -p "$OUT"
{
  echo "before $BEFORE"
  echo "after  $AFTER"
  echo "started $(date -u +%FT%TZ), $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg)"
  grep -m1 'model name' /proc/cpuinfo || true
} | tee "$OUT/machine.txt"

for k in $(seq 1 "$N"); do
  for label in before after; do
    echo "[alternate] $label $k/$N ($(date -u +%T), load $(cut -d' ' -f1 /proc/loadavg))" >&2
    (cd "$TREES/$label" && env -u PYTHONPATH "$PYTHON" -m bench.cli serve --scale --preset small --json \
        > "$OUT/${label}_$k.out" 2> "$OUT/${label}_$k.log") \
      || echo "[alternate] $label $k exited $? (its log: $OUT/${label}_$k.log)" >&2
    tail -n 1 "$OUT/${label}_$k.out" > "$OUT/${label}_$k.json" || true
    rm -f "$OUT/${label}_$k.out"
  done
done
echo "finished $(date -u +%FT%TZ), load average $(cut -d' ' -f1-3 /proc/loadavg)" | tee -a "$OUT/machine.txt"
"$PYTHON" "$REPO/results/serve_scale/alternate_summary.py" "$OUT"
