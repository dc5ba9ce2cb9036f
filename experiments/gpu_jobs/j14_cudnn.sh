source experiments/gpu_jobs/env.sh
# the fused-attention experiment: the 504-env evaluation tick in bf16 and in bf16-cudnn, same call
# usage: bash j14_cudnn.sh [SECONDS]: about 3/4 of SECONDS (default 540) for the tick, the rest for B = 1 and 32
limit=${1:-540}
( timeout $(( limit * 3 / 4 )) python -m benchmarks.eval_tick --precisions bf16,bf16-cudnn --ticks 3
  timeout $(( limit / 4 )) python -m benchmarks.sampling --batches 1,32 --precisions bf16,bf16-cudnn --torch-batches "" --reps 5
) 2>&1 | tee $OUT/cudnn.log | grep -v -i warp
