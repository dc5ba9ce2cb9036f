source experiments/gpu_jobs/env.sh
source experiments/gpu_jobs/snapshot.sh
# A GRPO run spans calls and sessions: its resume state (run.json, metrics, last checkpoint) is
# committed as experiments/run_state/NAME.tgz and unpacked here unless runs/main/NAME is already
# on this machine (still warm: that one, buffer and collection snapshot included, goes on).
mkdir -p runs/main
for t in experiments/run_state/*.tgz; do
  [ -e "$t" ] || continue
  name=$(basename "$t" .tgz)
  if [ -d "runs/main/$name" ]; then echo "run $name: the one on this machine goes on"
  else tar xzf "$t" && echo "run $name: resumed from $t"; fi
done
restore_results
# usage: bash j5_main.sh [SECONDS [MAIN_RESULT_ARGS...]]: main_result run under timeout SECONDS (default 540)
limit=${1:-540}; shift
mins=$(python -c "print(($limit - 20) / 60)")
( snapshot_every 60; snapper=$!  # a call cut off by the device time still returns what it finished
  timeout $limit python -m experiments.main_result run --max-minutes $mins "$@"
  kill $snapper; wait $snapper
  status=$(python -m experiments.main_result status "$@")
  grep -c '\[x\]' <<< "$status"
  snapshot force
  # the cache for the next call's first job: the GRPO run's programs or an evaluation's
  # (`--pretrained-only` calls run evaluations alone)
  if [[ " $* " != *" --pretrained-only "* ]] && grep -m1 '^\[ \]' <<< "$status" | grep -q '\] train'
  then pack_cache $GRPO_PROGRAMS; else pack_cache $EVAL_PROGRAMS; fi
  ls -la $OUT
) 2>&1 | tee $OUT/main.log | grep -v -i warn | grep -v 'it/s'
