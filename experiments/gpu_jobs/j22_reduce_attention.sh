source experiments/gpu_jobs/env.sh
# usage: bash j22_reduce_attention.sh [SECONDS]: the `reduce` attention kernel (products reduced over
# the head dim, heads last: no head transposes, no matmuls) against the default einsum one, same call:
# the 504-env evaluation tick (bf16 vs bf16-reduce, one process), the 16-env GRPO collection tick
# (tf32 vs tf32-reduce, one process each) and the NavDP-size sampler at B = 1 and 32 (bf16 vs
# bf16-reduce); about 2/5, 2/5 and 1/5 of SECONDS (default 560)
limit=${1:-560}
( timeout $(( limit * 2 / 5 )) python -m benchmarks.eval_tick --precisions bf16,bf16-reduce --ticks 3
  for p in tf32 tf32-reduce; do
    timeout $(( limit / 5 )) python -m benchmarks.collect_tick --preset paper --policy pretrained:navdp_small --precision $p
  done
  timeout $(( limit / 5 )) python -m benchmarks.sampling --batches 1,32 --precisions bf16,bf16-reduce --torch-batches "" --reps 5
) 2>&1 | tee $OUT/reduce_attention.log | grep -v -i warp
