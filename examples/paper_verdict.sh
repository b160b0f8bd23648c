#!/usr/bin/env bash
# Issue 11's comparison on the paper-scale set: 16 seeds per method, --seed 0 for all.
# put-near (6x6, 1 box): the five methods plus dqn-embodied with --hp v_input=psi and with
# --hp q_target_mix=0.5 (ablations of ours); goal and pickup-grey-box: the five methods.
# Step budgets: STEPS_PUT_NEAR, STEPS_GOAL, STEPS_PICKUP (README, "Step budgets", says how
# each was chosen from a measured dqn curve). Runs go PARALLEL at a time (one torch thread
# each) and resume (--resume) when the script is run again; then esc eval per task into
# docs/verdict/<task>/. SET defaults to the paper pipeline's set.
set -euo pipefail
SET=${SET:-artifacts/pipeline-paper/set}
OUT=${OUT:-artifacts/verdict}
common="--seeds 16 --eval-every 10000 --eval-episodes 20 --seed 0 --resume --json"
jobs=()
add() {  # add TASK STEPS NAME METHOD [options...]
  local task=$1 steps=$2 name=$3 method=$4; shift 4
  jobs+=("esc finetune --task $task --steps $steps --method $method --set $SET $common $* --out $OUT/$task/$name")
}
for task_steps in "put-near:${STEPS_PUT_NEAR:-150000}" "goal:${STEPS_GOAL:-150000}" \
                  "pickup-grey-box:${STEPS_PICKUP:-150000}"; do
  task=${task_steps%%:*}; steps=${task_steps#*:}
  for method in dqn-embodied dqn er dqn-vae dqn-no-text; do add $task $steps $method $method; done
done
add put-near "${STEPS_PUT_NEAR:-150000}" dqn-embodied-psi dqn-embodied --hp v_input=psi
add put-near "${STEPS_PUT_NEAR:-150000}" dqn-embodied-mix0.5 dqn-embodied --hp q_target_mix=0.5
printf '%s\n' "${jobs[@]}" | xargs -P "${PARALLEL:-2}" -I{} bash -c '{} > /dev/null'
for task in put-near goal pickup-grey-box; do
  esc eval --runs $OUT/$task/{dqn-embodied,dqn,er,dqn-vae,dqn-no-text} --out docs/verdict/$task
done
# the ablations, each against Algorithm 2 and dqn (eval pools by method, so one at a time)
for name in dqn-embodied-psi dqn-embodied-mix0.5; do
  esc eval --runs $OUT/put-near/$name $OUT/put-near/dqn --out docs/verdict/put-near-$name
done
