#!/bin/bash
# Same outputs as an earlier commit? Localize QUERIES on one database with an older tree and with this tree,
# then compare the two logs field by field (tools/compare_logs.py: "N/N records identical", exit 1 otherwise).
#
#   tools/refactor_check.sh OLD_TREE QUERIES DB OUT [ARGS ...] [--new-only ARGS ...]
#
# OLD_TREE  a checkout of the earlier commit (e.g. `git worktree add --detach ../old <commit>`)
# QUERIES   what `inloc localize --queries` takes: an InLoc-layout folder (e.g. `inloc synth --preset tiny`),
#           an image folder, or an RGB-D frames folder (then pass e.g. `--frames 300:450:5`)
# DB        a database built ONCE (`inloc build`); both runs read it
# OUT       old.txt / old.log.jsonl and new.txt / new.log.jsonl go here; an existing old log is reused (the
#           old tree's run is the slow, fixed half), the new one is always redone
# ARGS      extra `inloc localize` arguments for BOTH runs, e.g. `--set pnp.input=homography_inliers`,
#           `--frames 300:450:5`, `--preset fast`; after `--new-only`: for this tree's run only (e.g. turn a new
#           option off with `--set KEY=VALUE` to show that everything else is unchanged)
# Both runs pin BLAS / OpenMP / numba to one thread (GEMV sums, e.g. DenseVLAD's whitening, depend on the thread
# count). PYTHON: the interpreter (default: this repo's .venv, else python3); each run puts its tree's src first
# on PYTHONPATH.
set -euo pipefail
if [ $# -lt 4 ]; then
    sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//' >&2
    exit 2
fi
OLD=$(cd "$1" && pwd); Q=$(realpath -- "$2"); DB=$(realpath -- "$3"); O=$4; shift 4
BOTH=(); NEW_ONLY=(); dest=both
for x in "$@"; do
    if [ "$x" = --new-only ]; then dest=new; continue; fi
    if [ $dest = both ]; then BOTH+=("$x"); else NEW_ONLY+=("$x"); fi
done
HERE=$(cd "$(dirname "$0")/.." && pwd)
if [ -z "${PYTHON:-}" ]; then
    if [ -x "$HERE/.venv/bin/python" ]; then PYTHON=$HERE/.venv/bin/python; else PYTHON=python3; fi
fi
mkdir -p "$O"; O=$(cd "$O" && pwd)
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
# `inloc localize` exits 1 when some query failed: that is an output like any other, the logs compare it
run() {  # TREE NAME ARGS...
    local tree=$1 name=$2; shift 2
    (cd "$tree" && PYTHONPATH="$tree/src" "$PYTHON" -m inloc.cli localize "$DB" --queries "$Q" --out "$O/$name.txt" \
        "$@") || echo "($name run exited $?)" >&2
    [ -s "$O/$name.log.jsonl" ] || { echo "no log $O/$name.log.jsonl: the $name run did not localize" >&2; exit 2; }
}
[ -s "$O/old.log.jsonl" ] || run "$OLD" old ${BOTH[@]+"${BOTH[@]}"}
rm -f "$O/new.log.jsonl"
run "$HERE" new ${BOTH[@]+"${BOTH[@]}"} ${NEW_ONLY[@]+"${NEW_ONLY[@]}"}
exec "$PYTHON" "$HERE/tools/compare_logs.py" "$O/old.log.jsonl" "$O/new.log.jsonl"
