source experiments/gpu_jobs/env.sh
# j8 (eval tick at 504 envs, bf16, with a trace) then j12 (ray-caster table), in one call under ~560 s
( timeout 250 python -m benchmarks.eval_tick --precisions bf16 --ticks 3 --trace /tmp/trace
  find /tmp/trace -name perfetto_trace.json.gz -exec cp {} $OUT/ \;
) 2>&1 | tee $OUT/tick.log | grep -v -i warp
( timeout 270 python -m benchmarks.raycast --no-write
) 2>&1 | tee $OUT/raycast.log | grep -v -i warp
