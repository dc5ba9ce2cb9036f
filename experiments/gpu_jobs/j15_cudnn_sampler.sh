source experiments/gpu_jobs/env.sh
# the fused-attention experiment, sampler only (shorter than j14), bf16 vs bf16-cudnn in the same call:
# navdp-small at B = 504 (the main result's evaluation batch), then full NavDP at B = 32 and 1 (issue 2).
# usage: bash j15_cudnn_sampler.sh [SECONDS] (default 300)
limit=${1:-300}
( timeout $(( limit * 9 / 20 )) python -m benchmarks.sampling --preset navdp-small --batches 504 --precisions bf16,bf16-cudnn --torch-batches "" --reps 5
  timeout $(( limit * 11 / 20 )) python -m benchmarks.sampling --batches 32,1 --precisions bf16,bf16-cudnn --torch-batches "" --reps 5
) 2>&1 | tee $OUT/cudnn_sampler.log | grep -v -i warp
