source experiments/gpu_jobs/env.sh
( XLA_FLAGS=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL \
    timeout 100 python -m benchmarks.sampling --batches 1 --precisions bf16 --torch-batches "" --reps 10
  timeout 100 python -m benchmarks.sampling --batches 1 --precisions bf16 --torch-batches "" --unroll 10
  timeout 150 python -m benchmarks.sampling --breakdown --batches 1,32 --precisions bf16 --reps 5 --write
  cp benchmarks/RESULTS.md $OUT/RESULTS_v.md
  timeout 200 python -m benchmarks.env_step --batches 16 --ticks 10
) 2>&1 | tee $OUT/variants.log | grep -v Warning
