# the GRPO updates' micro-batch decided on the card, then the main-result jobs with it, one call:
# j21's benchmark (navdp-small, FT5, tf32; 16, 32 and 64 groups a micro-batch), then j5_main.sh
# with --micro-groups set to the fastest only if it is >= 10 % faster than 16 (the preset's), else
# 16 (`benchmarks.grpo_update.fastest_micro`). Pass the printed pick to the chain's later calls.
# usage: bash j23_micro_then_main.sh [SECONDS [MAIN_RESULT_ARGS...]] (default 570): the whole call's budget
limit=${1:-570}; shift; start=$(date +%s)
source experiments/gpu_jobs/env.sh
bash experiments/gpu_jobs/j21_update_micro.sh 230
micro=$(python -c "import sys; from benchmarks.grpo_update import fastest_micro; \
print(fastest_micro(open(sys.argv[1]).read()))" $OUT/update_micro.log 2>>$OUT/update_micro.log || echo 16)
echo "update micro-batch: $micro groups (picked after $(( $(date +%s) - start )) s)" | tee -a $OUT/update_micro.log
bash experiments/gpu_jobs/j5_main.sh $(( limit - ($(date +%s) - start) - 10 )) --micro-groups $micro "$@"
