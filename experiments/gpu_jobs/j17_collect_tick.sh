source experiments/gpu_jobs/env.sh
# usage: bash j17_collect_tick.sh [SECONDS]: the GRPO collection tick (paper preset, shipped
# navdp_small, 16 envs) against its sampler, reward and env step, and a trace of two whole ticks
( timeout ${1:-200} python -m benchmarks.collect_tick --preset paper --policy pretrained:navdp_small --trace /tmp/trace
  find /tmp/trace -name perfetto_trace.json.gz -exec cp {} $OUT/ \;
) 2>&1 | tee $OUT/collect_tick.log | grep -v -i warp
