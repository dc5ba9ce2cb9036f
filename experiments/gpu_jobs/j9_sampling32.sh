source experiments/gpu_jobs/env.sh
# issue 2's unmeasured rows: B = 32 against PyTorch (same run) and peak memory at B = 128
( timeout 270 python -m benchmarks.sampling --batches 32,128 --precisions bf16 --torch-batches 32 --reps 5 --torch-timeout 140 --write
  cp benchmarks/RESULTS.md $OUT/RESULTS_a.md
) 2>&1 | tee $OUT/sampling.log | grep -v Warning
