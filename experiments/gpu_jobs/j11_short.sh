# little device time left: B = 16 env step rolled vs unrolled (j10), then issue 2's B = 32 vs torch and B = 128 rows (j9)
bash experiments/gpu_jobs/j10_env16.sh
mkdir -p $OUT/j10 && mv $OUT/env16.log $OUT/j10/ 2>/dev/null
bash experiments/gpu_jobs/j9_sampling32.sh
