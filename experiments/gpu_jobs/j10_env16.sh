source experiments/gpu_jobs/env.sh
# the smallest call: env step at B = 16, MPC loops rolled (baseline) and unrolled, same machine
( timeout 65 python -m benchmarks.env_step --batches 16 --ticks 10
  timeout 65 python -m benchmarks.env_step --batches 16 --ticks 10 --mpc-unroll
) 2>&1 | tee $OUT/env16.log | grep -v -i warp
