#!/usr/bin/env bash
# Fidelity: does the domain adversary lower the domain probe on psi? At the small
# measurement scale (10 domains x 5k samples, VAE 2k steps, SF 3k steps), 3 SF seeds at each
# lambda_u in {0, 1, 10}; prints one line per run: lambda_u, seed, the fresh probe on psi and
# on phi, the adversary's own held-out accuracy and its last training batch's (chance = 1/10).
#
#   bash examples/adversary_probe.sh                        # the paper's adversary
#   FLAGS="--adversary-norm --adversary-steps 5" TAG=-fix LAMBDAS="1 10" \
#     bash examples/adversary_probe.sh                      # ours: the probe's view, 5 steps
# (lambda_u 0 trains psi without the adversary's gradient, so the flags cannot change it.)
set -euo pipefail
OUT=${OUT:-artifacts/adversary}
FLAGS=${FLAGS:-}
TAG=${TAG:-}
LAMBDAS=${LAMBDAS:-0 1 10}
esc collect --domains 10 --samples-per-domain 5000 --episode-length 100 --workers 1 --out $OUT/dataset --json > /dev/null
esc train-vae --dataset $OUT/dataset --steps 2000 --threads 1 --no-tensorboard --out $OUT/vae --json > /dev/null
for lu in $LAMBDAS; do
  for seed in 0 1 2; do
    run=$OUT/sf-lu$lu-s$seed$TAG
    # shellcheck disable=SC2086  # FLAGS is a list of options
    esc train-sf --dataset $OUT/dataset --vae $OUT/vae --steps 3000 --lambda-u $lu --seed $seed \
      $FLAGS --threads 1 --no-tensorboard --out $run --json > /dev/null
    python -c "import json; m=json.load(open('$run/manifest.json'))['metrics']; print($lu, $seed, m['domain_probe_accuracy'], m['domain_probe_accuracy_phi'], m['adversary_accuracy'], m.get('train_adv_acc_last'))"
  done
done
