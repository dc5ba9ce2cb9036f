source experiments/gpu_jobs/env.sh
( timeout 480 python -m benchmarks.grpo_iteration --preset paper --iterations 2 --episodes 16 --num-envs 16 --max-time 10 --write
  cp benchmarks/RESULTS.md $OUT/RESULTS_it.md
  timeout 120 python -m benchmarks.env_step --batches 16 --ticks 10 --mpc-unroll
) 2>&1 | tee $OUT/iteration.log
