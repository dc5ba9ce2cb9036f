source experiments/gpu_jobs/env.sh
# usage: bash j21_update_micro.sh [SECONDS]: the GRPO update at navdp-small (the main result's policy,
# FT5, K' = 7, 64 groups a minibatch, tf32 as in training) with 16 groups a micro-batch (the paper
# preset's, sized for NavDP) against 32 and 64 (one pass per minibatch), one process
# (benchmarks/grpo_update.py), within SECONDS (default 240)
limit=${1:-240}
( timeout $limit python -m benchmarks.grpo_update --preset navdp-small --precisions tf32 --micro-groups 16,32,64 --reps 5
) 2>&1 | tee $OUT/update_micro.log | grep -v -i warp
