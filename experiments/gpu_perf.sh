#!/usr/bin/env bash
# One GPU-machine call for issue 13's first step: StitchOPE.estimate at hopper shapes (experiments/bench_estimate.py,
# 1 trial, median of 3 warm runs, compile apart) under several XLA_FLAGS, each in its own process, then a profiler
# trace of the baseline at T_gen 64 (8 chunks: a trace small enough to come back). Run from the repo root with
# .gpu-wheels carried:
#   bash experiments/gpu_perf.sh OUT [SECONDS_PER_VARIANT]
# Returns OUT/perf_<i>.json per variant (its XLA_FLAGS are in meta.xla_flags), OUT/perf.log and OUT/profile.tgz.
set -u
out=${1:?usage: gpu_perf.sh OUT [SECONDS_PER_VARIANT]}; each=${2:-90}
source "$(dirname "$0")/gpu_env.sh"
gpu_name | tee "$out/device.txt"
variants=(
  ""
  "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
  "--xla_gpu_enable_command_buffer="
)
for i in "${!variants[@]}"; do
  echo "== variant $i: XLA_FLAGS='${variants[$i]}'" | tee -a "$out/perf.log"
  XLA_FLAGS="${variants[$i]}" timeout -k 5 "$each" python3 experiments/bench_estimate.py --trials 1 --repeats 3 \
    --out "$out/perf_$i.json" >> "$out/perf.log" 2>&1
  echo "rc=$?" | tee -a "$out/perf.log"; grep -E "^unroll|^\| ddpm" "$out/perf.log" | tail -n 1
done
timeout -k 5 "$each" python3 experiments/bench_estimate.py --trials 1 --repeats 1 --T-gen 64 --profile /tmp/profile \
  --out /tmp/profile.json >> "$out/perf.log" 2>&1; echo "profile rc=$?"
tar czf "$out/profile.tgz" -C /tmp profile 2>/dev/null
