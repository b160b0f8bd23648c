#!/usr/bin/env bash
# Issue 11's step budgets for goal and pickup-grey-box: dqn, SEEDS seeds (default 8: two
# 16-seed runs of 500k would take about 5 h side by side on 2 cores), --seed 0, 500k steps
# (the 150k curves in docs/budget/ stay at the floor). Both runs go side by side (one torch
# thread each) and resume (--resume) when the script is run again; esc eval of each run goes
# to docs/budget/<task>-500k/. A task's budget is where its dqn curve flattens (README).
set -euo pipefail
OUT=${OUT:-artifacts/budget}
STEPS=${STEPS:-500000}
SEEDS=${SEEDS:-8}
for task in goal pickup-grey-box; do
  esc finetune --task $task --method dqn --seeds "$SEEDS" --steps "$STEPS" --eval-every 10000 \
    --eval-episodes 20 --seed 0 --resume --json --out "$OUT/$task-dqn-500k" > /dev/null &
done
wait
for task in goal pickup-grey-box; do
  esc eval --runs "$OUT/$task-dqn-500k" --out "docs/budget/$task-500k"
done
