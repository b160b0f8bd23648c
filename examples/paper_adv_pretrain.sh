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
timed() {  # timed NAME command...
  local name=$1; shift
  /usr/bin/time -v -o "$LOG/$name.time" "$@" 2>&1 | tail -n 3
  grep -E 'Elapsed|Maximum resident' "$LOG/$name.time"
}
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
python - "$P" <<'EOF'
# Drop this machine's absolute input paths, so lineage goes by relative path alone
# (as examples/ship_pretrained.py does), then verify.
import json, sys
from pathlib import Path
from esc_cli.base.verify import verify_one
for kind in ("sf", "set"):
    path = Path(sys.argv[1]) / kind / "manifest.json"
    manifest = json.loads(path.read_text())
    for ref in manifest["inputs"].values():
        ref.pop("path", None)
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    assert verify_one(path.parent).ok, f"{path.parent}: verify failed"
EOF
du -sh $P/*
