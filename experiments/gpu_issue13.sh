#!/usr/bin/env bash
# One GPU-machine call for issue 13's measurements, each step in its own process and time limit, cheapest-to-lose
# last: (1) `StitchOPE.estimate` at hopper shapes with the D = 256 DDPM sampler, 1 and 5 trials per call, median of
# 3 warm runs, compile apart; (2) the same with DDIM at 32 steps, and DDPM with bfloat16 matmuls; (3) diffusion
# training steps/s at batch 128 and 1024; (4) the DDIM trade-off on the hopper suite (experiments/sampler_sweep.py: metrics and seconds per sampler,
# 5 trials), only when the trained hopper denoiser is there (runs/benchmark/hopper/eval/stitch/denoiser, from
# experiments/gpu_benchmark.sh: carry runs/benchmark/hopper; that run's STITCH-OPE row is the DDPM reference).
# Run from the repo root with .gpu-wheels carried:
#   bash experiments/gpu_issue13.sh OUT
# Returns OUT/issue13.tgz (every JSON and the log), OUT/issue13.log and OUT/device.txt.
set -u
out=${1:?usage: gpu_issue13.sh OUT}
source "$(dirname "$0")/gpu_env.sh"
gpu_name | tee "$out/device.txt"
work=/tmp/issue13; mkdir -p "$work"
log="$out/issue13.log"
step() {  # step NAME SECONDS command...
  local name=$1 limit=$2; shift 2
  echo "== $name ($(date -u +%T), limit ${limit}s): $*" | tee -a "$log"
  timeout -k 5 "$limit" "$@" >> "$log" 2>&1
  echo "$name rc=$?" | tee -a "$log"
}
step ddpm 200 python3 experiments/bench_estimate.py --trials 1,5 --repeats 3 --out "$work/estimate_ddpm.json"
step ddim32 70 python3 experiments/bench_estimate.py --trials 1,5 --repeats 3 --sampler ddim --sampler-steps 32 \
  --eta 0 --out "$work/estimate_ddim32.json"
step ddpm_bf16 200 python3 experiments/bench_estimate.py --trials 1,5 --repeats 3 --matmul-dtype bfloat16 \
  --out "$work/estimate_ddpm_bf16.json"
step train 110 python3 experiments/bench_train.py --batch 128 1024 --conv einsum --block 500 --repeats 3 \
  --out "$work/train.json"
run=runs/benchmark/hopper/eval; den=$run/stitch/denoiser
if [ -d "$den" ]; then  # --out the benchmark's run: the runner's denoiser directory, loaded (exported) or resumed
  step sweep 200 python3 experiments/sampler_sweep.py --task hopper --trials 5 --no-progress --repeats 2 \
    --samplers ddim:64,ddim:32,ddim:16,ddim:8 --out "$run"
  cp "$run/sampler_sweep.json" "$work/" 2>/dev/null
else
  echo "sweep skipped: no trained hopper denoiser at $den" | tee -a "$log"
fi
grep -E "^\|" "$log" | tail -n 30
tar czf "$out/issue13.tgz" -C /tmp issue13 2>/dev/null
