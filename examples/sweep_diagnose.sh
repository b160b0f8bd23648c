#!/usr/bin/env bash
# esc diagnose on put-near for every set of the sweep (examples/sweep_pieces.sh made them),
# then the README's table (examples/sweep_table.py).
set -euo pipefail
S=artifacts/sweep
for set in "$S"/set-*; do
  name=${set#"$S"/set-}
  esc diagnose --set "$set" --task put-near --episodes 400 --replay-episodes 2000 --seed 0 \
    --out "$S/diagnosis-$name" --json > /dev/null
  echo "diagnosed $name"
done
python examples/sweep_table.py "$S"/diagnosis-*
