source experiments/gpu_jobs/env.sh
# carry runs/main (unpacked from the previous call's run.tgz) when a GRPO run is in progress on a
# cold machine, and .whl/cache/ (the previous call's jaxcache.tgz.NN pieces) to skip compilations.
# On a still-warm machine carry no runs/main: the one there (buffer + collection snapshot) goes
# on mid-iteration, a carried one would replace it.
mkdir -p runs/main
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
    tar czf $OUT/run.tgz $files  # what exists: before iteration 0 ends only run.json
  fi
  pack_cache
  ls -la $OUT
) 2>&1 | tee $OUT/main.log | grep -v -i warn | grep -v 'it/s'
