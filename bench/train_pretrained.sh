#!/usr/bin/env bash
# Reproduces the pretrained tiny OccMamba that the closed loop loads by default (omega_jax/pretrained/occmamba_tiny_sim):
# the simulator's SemanticKITTI export with the closed loop's LiDAR (16 beams, -15..15 deg, 180 columns, 10 m),
# then train.py on the perception crop of the official grid (voxels x 0..31, y 112..143, z 8..23).
# Usage, from the repository root: bash bench/train_pretrained.sh DATA_DIR RUN_DIR [EPOCHS] [MODEL]
# (DATA_DIR is written when it holds no sequences yet; a GPU takes a few minutes, a 2-core CPU about an hour.)
# MODEL (default occmamba): any train.py --model, e.g. sconet for AGRNav's perception in the closed loop
# (rollout.py --perception sconet --checkpoint RUN_DIR/checkpoints/best).
set -euo pipefail
data=${1:?usage: train_pretrained.sh DATA_DIR RUN_DIR [EPOCHS]}
run=${2:?usage: train_pretrained.sh DATA_DIR RUN_DIR [EPOCHS]}
epochs=${3:-60}
model=${4:-occmamba}
if [ ! -d "$data/sequences" ]; then
  # Nine worlds: eight train (sequences 00-07), one valid (sequence 08).
  python -m omega_jax.loop.sim_dataset --out "$data" --world static --splits 8 1 0 --frames 10 \
    --azimuths 180 --elevations 16 --elevation-deg -15 15 --max-range 10
fi
python train.py --model "$model" --dataset "$data" --run-dir "$run" --frame-stride 5 \
  --data.crop-offset 0 112 8 --data.crop-shape 32 32 16 --data.max-points 3000 \
  --batch-size 8 --epochs "$epochs" --eval-every 10 --log-every 20 --checkpoint-every 1000
