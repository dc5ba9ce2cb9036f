source experiments/gpu_jobs/env.sh
# usage: bash j24_update_phase.sh [SECONDS]: the GRPO update phase as training runs it (paper preset,
# navdp_small, a 2,048-group buffer on disk, scored every 4 minibatches) with each chunk dispatched
# before the last one's results are read, against waiting for each chunk, one process
# (benchmarks/update_phase.py), within SECONDS (default 200)
limit=${1:-200}
( timeout $limit python -m benchmarks.update_phase --preset paper --policy pretrained:navdp_small --groups 2048 --repeats 3
) 2>&1 | tee $OUT/update_phase.log | grep -v -i warp | grep -v 'it/s'
