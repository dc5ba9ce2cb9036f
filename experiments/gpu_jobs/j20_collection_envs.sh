source experiments/gpu_jobs/env.sh
# usage: bash j20_collection_envs.sh [SECONDS]: whole GRPO collections (paper preset, shipped navdp_small,
# 64 episodes) at 16 envs (the protocol's) and at 64, one process, alternating (benchmarks/collection.py
# --compare-envs): does the 64-env tick's 1,104 groups/s hold over a collection? Within SECONDS (default 450)
limit=${1:-450}
( timeout $limit python -m benchmarks.collection --preset paper --policy pretrained:navdp_small \
    --compare-envs 16,64 --episodes 64 --repeats 1
) 2>&1 | tee $OUT/collection_envs.log | grep -v -i warp
