source experiments/gpu_jobs/env.sh
# j6 cut to fit ~450 s: the bf16 evaluation tick and its parts at 504 envs, a trace, the sampler's parts
( timeout 270 python -m benchmarks.eval_tick --precisions bf16 --ticks 5 --trace /tmp/trace
  find /tmp/trace -name perfetto_trace.json.gz -exec cp {} $OUT/ \;
  timeout 110 python -m benchmarks.sampling --preset navdp-small --breakdown --batches 504 --precisions bf16 --reps 3 --torch-batches ""
) 2>&1 | tee $OUT/profile.log | grep -v -i warp
