#!/usr/bin/env bash
# Pretrain the shipped navdp-small policy (jaxnav/pretrained/navdp_small) on one GPU.
#   bash experiments/pretrain_navdp_small.sh WORK_DIR [TRAIN_MINUTES]
# Expert data: the geodesic expert in 64 cluttered-hard and 64 home scenes (seeds 200-263,
# disjoint from the GRPO training pool 0-7 and the held-out 100-103), one env per scene,
# 400 ticks (40 s) each; then `small` pretraining (seed 0) for at most TRAIN_MINUTES. Run again
# with the same WORK_DIR (e.g. in the next device call) to skip collection and resume training.
# The critic's label is the current default (a point within 0.25 m of an obstacle along the path swept
# from the robot is a hit; turn commands are labelled where the robot stands); the shipped checkpoint was
# pretrained before that, with the equivalent of --collision-radius 0 --turns-as-paths --path-samples 0,
# and its critic head was re-fitted afterwards (refit-critic, see its model card).
set -euo pipefail
work=${1:?usage: $0 WORK_DIR [TRAIN_MINUTES]}
minutes=${2:-5}
scenes=$(python -c "print(','.join(f'{f}:{s}' for f in ('cluttered-hard', 'home') for s in range(200, 264)))")
if [ ! -f "$work/expert/collect.json" ]; then
    python -m experiments.pretrain collect --scenes "$scenes" --envs 128 --ticks 400 --episodes-per-scene 8 \
        --policy navdp-small --seed 0 --out "$work/expert"
fi
python -m experiments.pretrain train --data "$work/expert" --out "$work/run" --policy navdp-small --preset small \
    --seed 0 --max-minutes "$minutes" --resume
python -m experiments.pretrain export --run "$work/run" --out "$work/navdp_small" --overwrite
