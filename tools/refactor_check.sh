#!/bin/bash
# Issue 16 item 4: the staged pipeline gives the same outputs, bit for bit, as an earlier commit.
#   benchmarks/refactor_check.sh OLD_TREE BUILDING DB OUT
# OLD_TREE: a git worktree of the earlier commit (e.g. `git worktree add --detach ../old 382454f`); BUILDING: an
# InLoc-layout folder (e.g. `inloc synth --preset tiny`); DB: its database, built ONCE (both runs read it).
# The new run turns issue 13's speed options off and restores the acceptance rule before issue 17; both runs
# pin BLAS/OpenMP to one thread (GEMV sums, e.g. DenseVLAD's whitening, depend on the thread count).
set -euo pipefail
OLD=$1; B=$2; DB=$3; O=$4
HERE=$(cd "$(dirname "$0")/.." && pwd)
PY=${PYTHON:-python}
mkdir -p "$O"
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1
[ -f "$O/old.log.jsonl" ] || (cd "$OLD" && PYTHONPATH=src $PY -m inloc.cli localize "$DB" --queries "$B" --out "$O/old.txt")
rm -f "$O/new.log.jsonl"
(cd "$HERE" && PYTHONPATH=src $PY -m inloc.cli localize "$DB" --queries "$B" --out "$O/new.txt" --workers 1 \
    --set homography.rerank_first=0 --set homography.max_tentatives=0 --set pv.dedup_position_m=0 \
    --set pv.dedup_rotation_deg=0 --set acceptance.distinct_views=image --set acceptance.strong_coverage=1.0) || true
$PY "$HERE/benchmarks/compare_logs.py" "$O/old.log.jsonl" "$O/new.log.jsonl" --issue17
