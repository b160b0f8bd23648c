#!/usr/bin/env bash
# Each stage on its own, as the pipeline chains them, on a small dataset (a few minutes).
set -euo pipefail
A=artifacts/examples/by-hand
esc collect --domains 15 --samples-per-domain 5000 --out $A/dataset
esc train-vae --dataset $A/dataset --steps 1000 --out $A/vae
esc train-sf --dataset $A/dataset --vae $A/vae --steps 1000 --out $A/sf
esc build-set --dataset $A/dataset --sf $A/sf --k 500 --out $A/set
for method in dqn-embodied dqn dqn-no-text; do
  esc finetune --task put-near --method $method --set $A/set --seeds 2 --steps 20000 \
    --eval-every 5000 --eval-episodes 10 --out $A/runs/$method
done
esc eval --runs $A/runs/* --out $A/report
