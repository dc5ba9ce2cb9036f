source experiments/gpu_jobs/env.sh
# the shortest useful call: the bf16 evaluation tick and its parts at 504 envs, and a trace of it
( timeout 250 python -m benchmarks.eval_tick --precisions bf16 --ticks 3 --trace /tmp/trace
  find /tmp/trace -name perfetto_trace.json.gz -exec cp {} $OUT/ \;
) 2>&1 | tee $OUT/tick.log | grep -v -i warp
