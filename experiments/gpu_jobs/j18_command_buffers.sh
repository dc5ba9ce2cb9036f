source experiments/gpu_jobs/env.sh
# usage: bash j18_command_buffers.sh [sampler|env] (default: both pairs): XLA command buffers
# (CUDA graphs) with while loops and conditionals captured, against XLA's defaults, same call and card: the launch-bound cases,
# the NavDP sampler at B = 1 (issue 2) and the env step at B = 16 (issue 3). Each pair runs
# default first, then with the flag, in processes of their own (XLA_FLAGS is read at start-up).
CB=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL
only=${1:-}
( for flags in "" "$CB"; do
    [ "$only" = env ] && break
    echo "== XLA_FLAGS='$flags': sampler, B = 1"
    XLA_FLAGS="$flags" timeout 150 python -m benchmarks.sampling --batches 1 --precisions bf16 --torch-batches "" --reps 10
  done
  for flags in "" "$CB"; do
    [ "$only" = sampler ] && break
    echo "== XLA_FLAGS='$flags': env step, B = 16"
    XLA_FLAGS="$flags" timeout 130 python -m benchmarks.env_step --batches 16 --ticks 10
  done
) 2>&1 | tee $OUT/command_buffers.log | grep -v -i warp
