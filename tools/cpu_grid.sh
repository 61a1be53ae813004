#!/usr/bin/env bash
# The CPU reproduction grid (results/cpu-200k/README.md), restartable from any point: each
# step skips what is done and resumes what is not, so after a crash or a session's end the
# same command goes on.  Runs from a frozen copy of the code, outside the work tree:
#   GRID=~/mvruns tools/cpu_grid.sh freeze         # copy this checkout to $GRID/code (once)
#   cd $GRID && nohup setsid code/tools/cpu_grid.sh run >> grid.log 2>&1 < /dev/null &
#   $GRID/code/tools/cpu_grid.sh checkpoint        # minutes before a session ends: SIGUSR1
#   tools/cpu_grid.sh ship                         # finished runs -> results/$BUDGET, report
#   (run starts with `adopt`: runs shipped to results/$BUDGET go back into an empty $GRID as done)
# A run's checkpoint holds its replay buffer (hundreds of MB): it lives in $GRID only, and a
# new machine starts the unfinished run again (results/cpu-200k/runs.md).
# One run at a time with 2 torch threads (the fastest way through one run on 2 cores); RAD's
# two seeds first, because the budget's decision rule reads them; then the ViT methods, which
# Table I needs; RAD's own code last, a check of the RAD column that no other run waits for.
set -euo pipefail
GRID=${GRID:-$HOME/mvruns}
BUDGET=${BUDGET:-cpu-200k}
PY=${PY:-$GRID/code/.venv/bin/python}
here=$(cd "$(dirname "$0")/.." && pwd)
RESULTS=${RESULTS:-$here/results}
# the budget's length on cartpole-swingup; a run is finished when it logged an evaluation there
last_step() { "$PY" -c "import minivitrl as mv; print(mv.make_config('$BUDGET', task='cartpole-swingup').steps)"; }
finished() { grep -q "^eval,$2," "$1/metrics.csv" 2>/dev/null; }
# a run's folder is $BUDGET/<run> or $BUDGET-rad-reference/<run> below $GRID and below $RESULTS
# alike: ship copies its small files one way, adopt the other
copy_small() { mkdir -p "$2"; for f in config.json reference.json metrics.csv machine.jsonl; do [ ! -f "$1/$f" ] || cp "$1/$f" "$2/"; done; }
# a new machine has an empty $GRID: a run already shipped to results/ is finished, so its small
# files go back where the sweep and this driver look, and it is skipped instead of run again
adopt() {
  local steps shipped to
  steps=$(last_step)
  for shipped in "$RESULTS/$BUDGET"/*/ "$RESULTS/$BUDGET-rad-reference"/*/; do
    shipped=${shipped%/} to=$GRID/${shipped#"$RESULTS/"}
    finished "$shipped" "$steps" || continue
    [ -e "$to" ] && continue                                    # the grid's own folder wins
    copy_small "$shipped" "$to"
    echo "adopted $(basename "$shipped") from $shipped (finished, shipped)"
  done
}
case "${1:-}" in
  adopt) adopt;;
  freeze)
    mkdir -p "$GRID/code"
    (cd "$here" && git ls-files -z --cached --others --exclude-standard | tar -c --null -T - ) | tar -x -C "$GRID/code"
    echo "$(git -C "$here" rev-parse HEAD)$(git -C "$here" status --porcelain | grep -q . && echo ' plus uncommitted changes'), frozen $(date -u +%FT%TZ)" > "$GRID/code/VERSION"
    ln -sfn "$here/.venv" "$GRID/code/.venv"
    cat "$GRID/code/VERSION";;
  run)
    # the frozen code runs in the checkout's venv (freeze links it): a new work tree may not have one yet
    [ -x "$PY" ] || { echo "cpu_grid: no python at $PY: run 'make setup' in the checkout that froze" \
                           "$GRID/code (its .venv is linked there), then run again" >&2; exit 1; }
    export PYTHONPATH="$GRID/code" OMP_NUM_THREADS=2
    adopt
    sweep=("$PY" -m minivitrl sweep --tasks cartpole-swingup --seeds 1 2 --budget "$BUDGET"
           --workers 1 --threads 2 --out "$GRID/$BUDGET" --no-progress)
    echo "== $(date -u +%FT%TZ) RAD seeds";  "${sweep[@]}" --methods rad
    echo "== $(date -u +%FT%TZ) all methods"; "${sweep[@]}" --methods all
    # the RAD column's reference: one seed of RAD's own code (a clone, or an export with a
    # VERSION file naming its commit, in $GRID/rad), at the same settings and length
    ref=$GRID/$BUDGET-rad-reference
    if [ -d "$GRID/rad" ] && ! finished "$ref/cartpole-swingup-rad-reference-s1" "$(last_step)"; then
      echo "== $(date -u +%FT%TZ) RAD's code, seed 1"
      resume=(); [ -f "$ref/cartpole-swingup-rad-reference-s1/checkpoint.pt" ] && resume=(--resume)
      "$PY" "$GRID/code/tools/rad_reference.py" --rad-dir "$GRID/rad" --seed 1 --budget "$BUDGET" \
        --out "$ref" "${resume[@]}" >> "$ref.log" 2>&1
    fi
    echo "== $(date -u +%FT%TZ) grid done";;
  ship)
    # each finished run not yet shipped: its small files and a recording of its final policy
    # (`watch`, with the code that trained it) into results/$BUDGET, then `report` there again;
    # RAD's own code into results/$BUDGET-rad-reference (no recording: `watch` plays our agents)
    steps=$(last_step) shipped=0
    for run in "$GRID/$BUDGET"/*/ "$GRID/$BUDGET-rad-reference"/*/; do
      run=${run%/} rel=${run#"$GRID/"} to=$RESULTS/$rel
      finished "$run" "$steps" || continue                                  # not finished
      cmp -s "$run/metrics.csv" "$to/metrics.csv" && continue                 # shipped already
      copy_small "$run" "$to"
      [[ $rel != "$BUDGET/"* ]] || PYTHONPATH="$GRID/code" "$PY" -m minivitrl watch "$run" --out "$to/watch.gif"
      echo "shipped $(basename "$run") -> $to"; shipped=1
    done
    if [ $shipped = 1 ]; then "$PY" -m minivitrl report "$RESULTS/$BUDGET" --unit step; else echo "nothing new to ship"; fi;;
  checkpoint)
    # the sweep passes SIGUSR1 to its worker, which checkpoints at the end of its episode
    # (rad_reference.py does the same)
    pkill -USR1 -f "minivitrl sweep|tools/rad_reference.py" && echo "SIGUSR1 sent $(date -u +%FT%TZ)" \
      || echo "nothing of the grid is running";;
  *) echo "usage: GRID=DIR $0 freeze | run | ship | checkpoint | adopt" >&2; exit 2;;
esac
