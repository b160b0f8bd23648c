#!/usr/bin/env bash
# The paper-scale sf and set again, with the domain adversary given the probe's view (ours:
# `--adversary-norm --adversary-steps 5`, docs/train.md), everything else as the shipped
# pretrained/paper/ pieces: the same dataset (collected again, deterministic, so its id is
# the shipped pieces' 8f0556c38c60), the shipped vae, 100,000 SF steps, K = 10,000. Then
# `esc diagnose` of the new set on the three tasks, beside the shipped set's.
# Each stage runs under /usr/bin/time -v (wall time and peak memory in logs/paper-adv/) and
# resumes: run the script again after an interrupt and it goes on.
# Usage: bash examples/paper_adv_pretrain.sh   (writes pretrained/paper-adv/{sf,set} and
# logs/paper-adv/diagnose-TASK-{paper,paper-adv}/; the dataset goes to pretrained/paper/dataset, not shipped)
set -euo pipefail
D=pretrained/paper/dataset
P=pretrained/paper-adv
LOG=${LOG:-logs/paper-adv}
mkdir -p "$LOG"
. "$(dirname "$0")/timed.sh"
timed collect esc collect --domains 150 --samples-per-domain 1000000 --episode-length 100 \
  --workers 2 --out $D
timed train-sf esc train-sf --dataset $D --vae pretrained/paper/vae --steps 100000 \
  --adversary-norm --adversary-steps 5 --threads 2 --resume --out $P/sf
timed build-set esc build-set --dataset $D --sf $P/sf --k 10000 --out $P/set
for task in put-near pickup-grey-box goal; do
  for set in pretrained/paper/set $P/set; do
    tag=$(basename "$(dirname $set)")
    timed "diagnose-$task-$tag" esc diagnose --set $set --task $task \
      --out "$LOG/diagnose-$task-$tag"
  done
done
python examples/ship_pretrained.py --in-place $P/sf $P/set
du -sh $P/*
