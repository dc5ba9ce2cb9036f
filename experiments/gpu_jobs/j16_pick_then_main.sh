# the evaluations' precision decided on the card, then the main-result jobs in it, one call:
# the navdp-small sampler at B = 504 (the evaluation batch) in bf16 and bf16-cudnn, then
# j5_main.sh with --eval-precision bf16-cudnn only if it ran and was >= 10 % faster, else bf16.
# usage: bash j16_pick_then_main.sh [SECONDS] (default 545): the whole call's budget
limit=${1:-545}; start=$(date +%s)
source experiments/gpu_jobs/env.sh
timeout 170 python -m benchmarks.sampling --preset navdp-small --batches 504 --precisions bf16,bf16-cudnn \
  --torch-batches "" --reps 3 2>&1 | grep -v -i warp | tee $OUT/cudnn_sampler.log
prec=$(python - $OUT/cudnn_sampler.log <<'PY'
import re, sys
ms = dict(re.findall(r"B=504 jax (\S+): first call .* median ([0-9.]+) ms", open(sys.argv[1]).read()))
fast = "bf16" in ms and "bf16-cudnn" in ms and float(ms["bf16-cudnn"]) < 0.9 * float(ms["bf16"])
print("bf16-cudnn" if fast else "bf16")
PY
)
echo "evaluations' precision: $prec (picked after $(( $(date +%s) - start )) s)"
bash experiments/gpu_jobs/j5_main.sh $(( limit - ($(date +%s) - start) - 10 )) --eval-precision $prec
