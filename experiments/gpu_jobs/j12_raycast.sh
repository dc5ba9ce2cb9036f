source experiments/gpu_jobs/env.sh
# issue 3's ray-caster table (the session-3 figure is console-only): JAX vs mjx.ray vs one-core mj_multiRay
( timeout 300 python -m benchmarks.raycast --no-write
) 2>&1 | tee $OUT/raycast.log | grep -v -i warp
