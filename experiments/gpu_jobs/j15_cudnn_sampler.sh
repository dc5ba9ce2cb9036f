source experiments/gpu_jobs/env.sh
# the fused-attention experiment, sampler only (shorter than j14): bf16 vs bf16-cudnn at B = 1, 32 and
# 504 (the main result's evaluation batch), same call. usage: bash j15_cudnn_sampler.sh [SECONDS]
timeout ${1:-300} python -m benchmarks.sampling --batches 504,32,1 --precisions bf16,bf16-cudnn --torch-batches "" --reps 5 \
  2>&1 | tee $OUT/cudnn_sampler.log | grep -v -i warp
