#!/usr/bin/env bash
# Interop on small data (under a minute): a dataset to Minari and back, a short training run
# with its TensorBoard files, and the overview of what was built. Needs pip install -e '.[minari]'.
set -euo pipefail
A=artifacts/examples/interop
M=$A/minari  # a Minari root of its own, so ~/.minari is left alone
esc collect --domains 3 --samples-per-domain 2000 --out $A/dataset
esc export minari $A/dataset --dataset-id esc/minigrid-random-v0 --minari-path $M --force
MINARI_DATASETS_PATH=$M python -c "
import minari
d = minari.load_dataset('esc/minigrid-random-v0')
print(d.total_episodes, 'episodes,', d.total_steps, 'steps;', d.observation_space, d.action_space)"
esc import minari esc/minigrid-random-v0 --minari-path $M --out $A/imported
esc train-vae --dataset $A/imported --steps 200 --out $A/vae   # writes $A/vae/tensorboard/
esc ls $A
esc ls $A --tree
echo "watch the runs: pip install tensorboard && tensorboard --logdir $A"
