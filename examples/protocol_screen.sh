#!/usr/bin/env bash
# Issue 22's screen, on dqn only: 8 seeds x 150k steps per task, --seed 100 (the 16-seed
# confirmation uses seeds 0-15, which the screen never saw), 50 episodes per evaluation.
#   paper:        today's protocol, scored at epsilon 0 (curves.csv) and 0.05 (curves-eps0.05.csv)
#   <change>:     from epsilon 0.05, one change at a time (scored at 0.05)
# Runs go PARALLEL at a time; a finished run is kept without weights in KEEP/<task>/<row>
# and not run again; an interrupted one resumes. TASKS and ROWS pick what runs, in order.
set -euo pipefail
OUT=${OUT:-artifacts/protocol}
KEEP=${KEEP:-docs/protocol/runs}
TASKS=${TASKS:-pickup-grey-box goal put-near}
ROWS=${ROWS:-paper n_step3 learning_starts10k onehot huber_clip10 double}
common="--method dqn --seeds 8 --steps ${STEPS:-150000} --eval-every 10000 --eval-episodes 50 --seed 100 --resume --json"
options_of() {
  case $1 in
    paper) echo "--eval-epsilon 0,0.05";;
    n_step3) echo "--eval-epsilon 0.05 --hp n_step=3";;
    learning_starts10k) echo "--eval-epsilon 0.05 --hp learning_starts=10000";;
    onehot) echo "--eval-epsilon 0.05 --hp obs_encoding=onehot";;
    huber_clip10) echo "--eval-epsilon 0.05 --hp loss=huber --hp max_grad_norm=10";;
    double) echo "--eval-epsilon 0.05 --hp double=true";;
    combined) echo "--eval-epsilon 0.05 ${COMBINED:?COMBINED=the --hp options of the combined row}";;
    *) echo "unknown row $1" >&2; exit 2;;
  esac
}
jobs=()
for row in $ROWS; do
  for task in $TASKS; do
    [ -f "$KEEP/$task/$row/manifest.json" ] && continue
    jobs+=("esc finetune --task $task $common $(options_of "$row") --out $OUT/$task/$row > $OUT/logs/$task-$row.log 2>&1 && python examples/keep_curves.py $OUT/$task/$row $KEEP/$task/$row")
  done
done
mkdir -p "$OUT/logs"
printf '%s\n' "${jobs[@]}" | xargs -P "${PARALLEL:-2}" -I{} bash -c '{}' ||
  echo "some runs did not complete (see $OUT/logs)"
