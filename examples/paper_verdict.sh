#!/usr/bin/env bash
# Issue 11's comparison on the paper-scale set: 16 seeds per method, --seed 0 for all.
# put-near (6x6, 1 box): the five methods plus dqn-embodied with --hp v_input=psi and with
# --hp q_target_mix=0.5 (ablations of ours); goal and pickup-grey-box: the five methods.
# Step budgets: STEPS_PUT_NEAR, STEPS_GOAL, STEPS_PICKUP (README, "Step budgets", says how
# each was chosen from a measured dqn curve). TASKS picks the tasks (default all three).
# Runs go PARALLEL at a time (one torch thread each) and resume (--resume) when the script
# is run again, from the repository's root; then esc eval per task into docs/verdict/<task>/.
# Each finished run is kept without its weights in KEEP/<task>/<name> (docs/verdict/runs:
# small, committed; examples/keep_curves.py); a kept run is not run again, and eval reads
# the kept runs, so the comparison can be finished over several checkouts. SET defaults to
# the shipped paper set (pretrained/paper/set, the paper pipeline's set a6befd0d37b2).
# WAIT_SET=1 lets the jobs that need the set wait for its manifest (for a build-set still
# running), while dqn and dqn-no-text, which need nothing, start at once.
set -euo pipefail
SET=${SET:-pretrained/paper/set}
OUT=${OUT:-artifacts/verdict}
KEEP=${KEEP:-docs/verdict/runs}
TASKS=${TASKS:-put-near goal pickup-grey-box}
common="--seeds 16 --eval-every 10000 --eval-episodes 20 --seed 0 --resume --json"
wait_set=""
if [ "${WAIT_SET:-0}" = 1 ]; then wait_set="until [ -f $SET/manifest.json ]; do sleep 20; done; "; fi
steps_of() {
  case $1 in put-near) echo "${STEPS_PUT_NEAR:-150000}";; goal) echo "${STEPS_GOAL:-150000}";;
             pickup-grey-box) echo "${STEPS_PICKUP:-150000}";; esac
}
jobs=()
add() {  # add TASK NAME METHOD [options...]
  local task=$1 name=$2 method=$3 wait=""; shift 3
  if [ -f "$KEEP/$task/$name/manifest.json" ]; then return; fi  # finished in an earlier checkout
  case $method in dqn-embodied|dqn-vae|er) wait=$wait_set;; esac
  jobs+=("${wait}esc finetune --task $task --steps $(steps_of "$task") --method $method --set $SET $common $* --out $OUT/$task/$name && python examples/keep_curves.py $OUT/$task/$name $KEEP/$task/$name")
}
# METHODS picks the methods (default all five); the jobs go method by method, each method
# on every task, so that the tasks advance together
for method in ${METHODS:-dqn-embodied dqn dqn-no-text dqn-vae er}; do
  for task in $TASKS; do add "$task" $method $method; done
done
if [[ " $TASKS " == *" put-near "* && -z "${METHODS:-}" ]]; then
  add put-near dqn-embodied-psi dqn-embodied --hp v_input=psi
  add put-near dqn-embodied-mix0.5 dqn-embodied --hp q_target_mix=0.5
fi
printf '%s\n' "${jobs[@]}" | xargs -P "${PARALLEL:-2}" -I{} bash -c '({}) > /dev/null' ||
  echo "some runs did not complete (their errors are above); the complete ones are evaluated"
# esc eval per task once all five methods' runs are complete
for task in $TASKS; do
  missing=""
  for method in dqn-embodied dqn er dqn-vae dqn-no-text; do
    [ -f "$KEEP/$task/$method/manifest.json" ] || missing="$missing $method"
  done
  if [ -n "$missing" ]; then echo "docs/verdict/$task: not evaluated yet, no complete run of:$missing"; continue; fi
  esc eval --runs $KEEP/$task/{dqn-embodied,dqn,er,dqn-vae,dqn-no-text} --out docs/verdict/$task
done
# the ablations (ours): eval labels each as dqn-embodied[name=value] and compares Algorithm 2
# with it and with dqn
ablations=("$KEEP"/put-near/{dqn-embodied,dqn-embodied-psi,dqn-embodied-mix0.5,dqn})
complete=1
for run in "${ablations[@]}"; do [ -f "$run/manifest.json" ] || complete=0; done
if [[ " $TASKS " == *" put-near "* && $complete = 1 ]]; then
  esc eval --runs "${ablations[@]}" --out docs/verdict/put-near-ablations
fi
