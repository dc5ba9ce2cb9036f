source experiments/gpu_jobs/env.sh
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
# usage: bash j5_main.sh [SECONDS [MAIN_RESULT_ARGS...]]: main_result run under timeout SECONDS (default 540)
limit=${1:-540}; shift
mins=$(python -c "print(($limit - 20) / 60)")
( timeout $limit python -m experiments.main_result run --max-minutes $mins "$@"
  python -m experiments.main_result status | grep -c '\[x\]'
  tar czf $OUT/results.tgz experiments/results
  d=$(ls -td runs/main/*/ 2>/dev/null | head -1)
  if [ -n "$d" ]; then
    top=$(ls "$d/checkpoints" | grep -E '^[0-9]+$' | sort -n | tail -1)
    files=$(for f in "$d/run.json" "$d/metrics.jsonl" "$d/checkpoints/$top"; do [ -e "$f" ] && [ "$f" != "$d/checkpoints/" ] && echo "$f"; done)
    mkdir -p $OUT/run_state  # copy back into experiments/run_state/ and commit
    tar czf $OUT/run_state/$(basename "$d").tgz $files  # what exists: before iteration 0 ends only run.json
  fi
  pack_cache
  ls -la $OUT
) 2>&1 | tee $OUT/main.log | grep -v -i warn | grep -v 'it/s'
