#!/usr/bin/env bash
# The README's 16 seeds x 150,000 steps on put-near (default size), every method with its
# defaults, two runs at a time (one torch thread each), then esc eval. SET is the set the
# set-dependent methods use (default: the `small` pipeline's), EMBODIED_SETS more sets for
# extra dqn-embodied runs (name=path ...). Each run resumes if interrupted (--resume).
set -euo pipefail
SET=${SET:-artifacts/pipeline-small/set}
OUT=${OUT:-artifacts/online}
common="--task put-near --seeds 16 --steps 150000 --eval-every 10000 --eval-episodes 20 --seed 0 --resume --json"
jobs=()
for method in ${METHODS:-dqn-embodied dqn er dqn-vae dqn-no-text}; do
  name=$method; [ "$method" = dqn-embodied ] && name=small-dqn-embodied
  jobs+=("esc finetune --method $method --set $SET $common --out $OUT/$name")
done
for pair in ${EMBODIED_SETS:-}; do
  jobs+=("esc finetune --method dqn-embodied --set ${pair#*=} $common --out $OUT/${pair%%=*}-dqn-embodied")
done
printf '%s\n' "${jobs[@]}" | xargs -P "${PARALLEL:-2}" -I{} bash -c '{} > /dev/null'
