#!/usr/bin/env bash
# Trains a tiny completion network for the closed loop on the simulator's SemanticKITTI export, seen through the
# loop's sensor, on the perception crop of the official grid (voxels x 0..31, y 112..143, z 8..23).
# Usage, from the repository root: bash bench/train_pretrained.sh DATA_DIR RUN_DIR [EPOCHS] [MODEL] [SENSOR]
#   SENSOR camera (default): the loop's forward depth camera with the D435i's noise, 40 train / 5 valid / 5 test
#     `static` worlds of 12 frames, 30 % of them airborne, labelled only in the crop; this recipe trained the
#     shipped omega_jax/ssc/pretrained/occmamba_tiny_camera (see docs/benchmark-journal.md).
#   SENSOR lidar: the loop's 16-beam LiDAR (16 beams, -15..15 deg, 180 columns, 10 m), 8 train / 1 valid worlds
#     of 10 frames on the ground: the recipe of omega_jax/ssc/pretrained/occmamba_tiny_sim (the loop's default),
#     which was trained on seeds 0-8 and 60 epochs.
# The worlds' layout seeds start at 1000, apart from every protocol layout (static 0..99, dynamic 100000..,
# validation layouts 7000000..), so no network is trained on a layout it is scored on.
# DATA_DIR is written first (worlds already there are kept, so an interrupted export resumes); a GPU trains in a few
# minutes, a 2-core CPU in about an hour. MODEL (default occmamba): any train.py --model, e.g. sconet for
# AGRNav's perception (rollout.py --perception sconet --checkpoint RUN_DIR).
set -euo pipefail
data=${1:?usage: train_pretrained.sh DATA_DIR RUN_DIR [EPOCHS] [MODEL] [SENSOR]}
run=${2:?usage: train_pretrained.sh DATA_DIR RUN_DIR [EPOCHS] [MODEL] [SENSOR]}
epochs=${3:-10}
model=${4:-occmamba}
sensor=${5:-camera}
crop=(--label-offset 0 112 8 --label-shape 32 32 16)
case "$sensor" in
  camera) export_args=(--world static --seed 1000 --splits 40 5 5 --frames 12 --sensor loop-camera
                       --noise.sigma-quadratic 0.0036 --noise.grazing-deg 75 --noise.dropout 0.01
                       --poses ground+air --air-fraction 0.3 --air-height 0.1 2.5 "${crop[@]}") ;;
  lidar) export_args=(--world static --seed 1000 --splits 8 1 0 --frames 10
                      --azimuths 180 --elevations 16 --elevation-deg -15 15 --max-range 10 "${crop[@]}") ;;
  *) echo "train_pretrained.sh: SENSOR must be camera or lidar, got $sensor" >&2; exit 2 ;;
esac
python -m omega_jax.loop.sim_dataset --out "$data" "${export_args[@]}"  # skips the worlds already written
python train.py --model "$model" --dataset "$data" --run-dir "$run" --frame-stride 5 \
  --data.crop-offset 0 112 8 --data.crop-shape 32 32 16 --data.max-points 3840 \
  --batch-size 8 --epochs "$epochs" --eval-every 2 --log-every 20 --checkpoint-every 120
