#!/usr/bin/env bash
# The pre-trained pieces of the diagnose sweep (README, "Sweeping the choices the paper leaves
# open"): one factor at a time from the defaults, on the `small` scale's dataset and vae
# (30 domains x 10,000 samples, 3,000 VAE and SF steps). Run from the repository root after
# `esc pipeline --scale small` (or its first four stages) made artifacts/pipeline-small/.
set -euo pipefail
P=artifacts/pipeline-small
S=artifacts/sweep
sf() {  # sf NAME [train-sf options...]
  local name=$1; shift
  esc train-sf --dataset $P/dataset --vae ${VAE:-$P/vae} --steps 3000 --threads 1 \
    --out $S/sf-$name "$@"
}
set_() {  # set_ NAME SF K
  esc build-set --dataset $P/dataset --sf $2 --k $3 --out $S/set-$1
}
sf default
sf next --cumulant next
for g in 0.5 0.8 0.99; do sf gamma$g --gamma $g; done
sf lambda-l0 --lambda-l 0
sf lambda-l10 --lambda-l 10
sf lambda-u0 --lambda-u 0
esc train-vae --dataset $P/dataset --steps 3000 --threads 1 --latent-dim 128 --out $S/vae-128
VAE=$S/vae-128 sf latent128
for name in default next gamma0.5 gamma0.8 gamma0.99 lambda-l0 lambda-l10 lambda-u0 latent128; do
  set_ $name-k10000 $S/sf-$name 10000
done
set_ default-k1000 $S/sf-default 1000
set_ default-k50000 $S/sf-default 50000
# the best of each factor by offline_success_embodied (README, sweep table), combined:
# cumulant next, gamma 0.8, latent dim 128, lambda_l 0, lambda_u 0, K 50,000 (and 10,000)
VAE=$S/vae-128 sf best --cumulant next --gamma 0.8 --lambda-l 0 --lambda-u 0
set_ best-k10000 $S/sf-best 10000
set_ best-k50000 $S/sf-best 50000
