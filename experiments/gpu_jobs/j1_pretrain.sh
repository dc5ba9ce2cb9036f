source experiments/gpu_jobs/env.sh
budget=${1:-540}   # seconds for the whole job
t0=$SECONDS
pack() { cp /tmp/pt/expert/collect.json $OUT/ 2>/dev/null; cp /tmp/pt/run/*.jsonl /tmp/pt/run/*.json /tmp/pt/run/*.png $OUT/ 2>/dev/null
         tar czf $OUT/navdp_small.tgz -C /tmp/pt navdp_small; ls -la $OUT; }
( bash experiments/pretrain_navdp_small.sh /tmp/pt 0.05 && pack
  left=$(( budget - (SECONDS - t0) - 45 ))
  echo "collection + first export took $((SECONDS - t0)) s; training for $left s more"
  mins=$(python -c "print(max(0.5, $left / 60))")
  bash experiments/pretrain_navdp_small.sh /tmp/pt $mins && pack
  pack_cache
) 2>&1 | tee $OUT/pretrain.log | grep -v -i warning
