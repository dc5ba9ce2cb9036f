source experiments/gpu_jobs/env.sh
# JAX rows first come regardless: the PyTorch baseline runs in its own process, cut at --torch-timeout
( timeout 330 python -m benchmarks.sampling --batches 32,128 --precisions bf16 --torch-batches 32 --reps 5 --torch-timeout 200 --write
  cp benchmarks/RESULTS.md $OUT/RESULTS_a.md
  timeout 200 python -m benchmarks.sampling --batches 1 --precisions bf16 --torch-batches 1 --reps 10 --torch-timeout 120 --write
  cp benchmarks/RESULTS.md $OUT/RESULTS_b.md
) 2>&1 | tee $OUT/sampling.log | grep -v Warning
