source experiments/gpu_jobs/env.sh
# where a 504-env evaluation tick goes (sampler vs env step), bf16 then tf32, and a profiler trace of bf16 ticks
( timeout 330 python -m benchmarks.eval_tick --precisions bf16,tf32 --ticks 5 --trace /tmp/trace
  find /tmp/trace -name perfetto_trace.json.gz -exec cp {} $OUT/ \;
  timeout 150 python -m benchmarks.sampling --preset navdp-small --breakdown --batches 504 --precisions bf16 --reps 3
) 2>&1 | tee $OUT/profile.log | grep -v -i warp
