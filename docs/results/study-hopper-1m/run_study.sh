#!/usr/bin/env bash
# Run (or resume) the 1M study from a worktree fixed at the preregistered commit, two workers, and commit
# each job's results into this folder as they land. Safe to start again after any interruption: the grid
# skips finished jobs, evaluates jobs whose training finished (model.pt committed), restarts the rest.
#   bash docs/results/study-hopper-1m/run_study.sh            # from the repository root
#   bash docs/results/study-hopper-1m/run_study.sh --encoders mlp --failures none --workers 1   # a slice
# Extra arguments go to `sensorppo grid` after the defaults (a later --workers replaces the default 2). The
# grid writes no report: the report is the current code's (`sensorppo report docs/results/study-hopper-1m`).
set -euo pipefail
COMMIT=c9ad828
ROOT=$(git rev-parse --show-toplevel)
STUDY=docs/results/study-hopper-1m
WT=${STUDY_WORKTREE:-$ROOT/../study-hopper-1m-worktree}
PY=${PYTHON:-$ROOT/.venv/bin/python}
cd "$ROOT"
if [ ! -d "$WT" ]; then git worktree add --detach "$WT" "$COMMIT"; fi
[ "$(git -C "$WT" rev-parse --short=7 HEAD)" = "$COMMIT" ] || { echo "worktree $WT is not at $COMMIT" >&2; exit 1; }
mkdir -p "$ROOT/runs"
# The grid runs the worktree's code (PYTHONPATH first on sys.path), writing into this folder.
(cd "$WT" && PYTHONPATH="$WT" nohup "$PY" -m sensorppo.cli grid --spec "$WT/$STUDY/spec.toml" \
    --out "$ROOT/$STUDY" --workers 2 --no-report "$@" >> "$ROOT/runs/study-hopper-1m-grid.log" 2>&1) &
GRID=$!
commit_landed() {
    # A job is committed once its training finished (status.json done: model.pt and snapshots are final),
    # and again as its evaluation files land.
    for status in "$STUDY"/Hopper-v4/*/*/seeds-*/status.json; do
        [ -f "$status" ] || continue
        grep -q '"state": "done"' "$status" || continue
        job=$(dirname "$status")
        git add -- "$job" 2>/dev/null || continue  # another commit holds the index: next round
        if ! git diff --cached --quiet -- "$job" 2>/dev/null; then
            git commit -q -m "1M study: ${job#"$STUDY"/Hopper-v4/} results" -- "$job" || true
        fi
    done
}
while kill -0 "$GRID" 2>/dev/null; do commit_landed; sleep 120; done
commit_landed
