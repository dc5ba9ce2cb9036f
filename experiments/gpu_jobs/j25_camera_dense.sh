source experiments/gpu_jobs/env.sh
# usage: bash j25_camera_dense.sh [SECONDS]: the env step with the dense camera trace (every primitive
# against every ray, fixed-count loops: no while-loop condition read back per trip) against the tiled
# one, same process: issue 3's B = 16 (and 64) on cluttered-easy, then B = 16 on cluttered-hard (the
# main result's family); about 3/5 and 2/5 of SECONDS (default 400: at 300 the first process ran out
# before its B = 64 rows on an H100)
limit=${1:-400}
( timeout $(( limit * 3 / 5 )) python -m benchmarks.env_step --batches 16 64 --ticks 10 --camera-traces tiles dense
  timeout $(( limit * 2 / 5 )) python -m benchmarks.env_step --family cluttered-hard --batches 16 --ticks 10 --camera-traces tiles dense
) 2>&1 | tee $OUT/camera_dense.log | grep -v -i warp
