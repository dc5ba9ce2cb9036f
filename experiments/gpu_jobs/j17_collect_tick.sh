source experiments/gpu_jobs/env.sh
# usage: bash j17_collect_tick.sh [SECONDS]: the GRPO collection tick (paper preset, shipped
# navdp_small) against its sampler, reward and env step, timed 200 ticks after the reset (robots
# moving, some in contact: `--advance`), at 16 envs (the protocol's) with a trace of two whole
# ticks, then at 64 envs (how a tick scales with the batch), half of SECONDS each
limit=${1:-300}
( timeout $((limit / 2)) python -m benchmarks.collect_tick --preset paper --policy pretrained:navdp_small --advance 200 --trace /tmp/trace
  find /tmp/trace -name perfetto_trace.json.gz -exec cp {} $OUT/ \;
  timeout $((limit / 2)) python -m benchmarks.collect_tick --preset paper --policy pretrained:navdp_small --advance 200 --num-envs 64
) 2>&1 | tee $OUT/collect_tick.log | grep -v -i warp
