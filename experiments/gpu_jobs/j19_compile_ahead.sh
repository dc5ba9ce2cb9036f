source experiments/gpu_jobs/env.sh
# usage: bash j19_compile_ahead.sh [SECONDS]: a cold GRPO iteration (paper preset, shipped navdp_small,
# 16 episodes) with the update compiled after vs during its collection, one fresh process each,
# no compilation cache (benchmarks/compile_ahead.py), within SECONDS (default 540)
limit=${1:-540}
( timeout $limit python -m benchmarks.compile_ahead --preset paper --policy pretrained:navdp_small --episodes 16 --repeats 1
) 2>&1 | tee $OUT/compile_ahead.log | grep -v -i warp
