#!/usr/bin/env bash
# One GPU-machine call that does the hopper benchmark's eval phase and then as many of issue 13's measurements as
# fit in TOTAL seconds, each step in its own process and time limit (for when device time allows only one call):
#   1. experiments/gpu_benchmark.sh OUT EVAL_S hopper eval (the estimators missing from runs/benchmark/hopper/eval/
#      results.json: seed it with the finished rows to train and run only STITCH-OPE and DWM);
#   2. diffusion training steps/s at batch 128 (experiments/bench_train.py);
#   3. the sampler trade-off on the hopper suite with that run's denoiser (experiments/sampler_sweep.py, 5 trials:
#      DDPM over all D steps, then DDIM at 32 / 16 / 8 steps; median of 3 warm estimates each, compile apart);
#   4. StitchOPE.estimate at hopper shapes, 1 trial per call (experiments/bench_estimate.py, median of 3).
#   bash experiments/gpu_hopper_and_perf.sh OUT [TOTAL_S] [EVAL_S]      (carry .gpu-wheels and runs/benchmark/hopper)
# Returns what gpu_benchmark.sh returns, plus OUT/perf.tgz (the JSONs of steps 2-4) and OUT/perf.log.
set -u
out=${1:?usage: gpu_hopper_and_perf.sh OUT [TOTAL_S] [EVAL_S]}; total=${2:-570}; eval_s=${3:-300}
start=$(date +%s)
bash "$(dirname "$0")/gpu_benchmark.sh" "$out" "$eval_s" hopper eval
source "$(dirname "$0")/gpu_env.sh"
work=/tmp/perf; mkdir -p "$work"; log="$out/perf.log"
step() {  # step NAME SECONDS command...: runs for min(SECONDS, what is left of TOTAL); skipped under 30 s
  local name=$1 limit=$2; shift 2
  local left=$(( total - ($(date +%s) - start) ))
  (( left < limit )) && limit=$left
  if (( limit < 30 )); then echo "$name skipped: ${left}s left" | tee -a "$log"; return; fi
  echo "== $name ($(date -u +%T), limit ${limit}s): $*" | tee -a "$log"
  timeout -k 5 "$limit" "$@" >> "$log" 2>&1
  echo "$name rc=$?" | tee -a "$log"
}
step train 60 python3 experiments/bench_train.py --batch 128 --conv einsum --block 500 --repeats 3 \
  --out "$work/train.json"
run=runs/benchmark/hopper/eval
if [ -d "$run/stitch/denoiser" ]; then
  step sweep 200 python3 experiments/sampler_sweep.py --task hopper --trials 5 --no-progress --repeats 2 \
    --samplers ddpm,ddim:32,ddim:16,ddim:8 --out "$run"
  cp "$run/sampler_sweep.json" "$work/" 2>/dev/null
fi
step estimate1 120 python3 experiments/bench_estimate.py --trials 1 --repeats 3 --out "$work/estimate_ddpm.json"
grep -E "^\|" "$log" | tail -n 20
tar czf "$out/perf.tgz" -C /tmp perf 2>/dev/null
