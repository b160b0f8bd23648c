#!/usr/bin/env bash
# The paper-scale pre-training: the `paper` row of SCALES, stage by stage, each
# under /usr/bin/time -v so the README's scale table gets measured wall time and peak memory.
# Same configs as `esc pipeline --scale paper`, so the pipeline reuses these artifacts.
# Every stage resumes: run the script again after an interrupt and it goes on.
# Usage: bash examples/paper_pretrain.sh [OUT]   (default artifacts/pipeline-paper)
set -euo pipefail
P=${1:-artifacts/pipeline-paper}
LOG=${LOG:-logs/paper}
mkdir -p "$LOG"
. "$(dirname "$0")/timed.sh"
timed collect esc collect --domains 150 --samples-per-domain 1000000 --episode-length 100 \
  --workers 2 --out $P/dataset
timed train-vae esc train-vae --dataset $P/dataset --steps 100000 --resume --out $P/vae
timed train-sf esc train-sf --dataset $P/dataset --vae $P/vae --steps 100000 --resume --out $P/sf
timed build-set esc build-set --dataset $P/dataset --sf $P/sf --k 10000 --out $P/set
du -sh $P/*
