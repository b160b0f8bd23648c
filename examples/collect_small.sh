#!/usr/bin/env bash
# Collect a small pre-training dataset (15 domains = every layout once, 10k samples each)
# and show its manifest. Runs in about a minute on 2 cores.
set -euo pipefail
esc collect --domains 15 --samples-per-domain 10000 --out artifacts/examples/dataset-15x10k
esc info artifacts/examples/dataset-15x10k
