#!/usr/bin/env bash
# One GPU-machine call of `experiments/benchmark.py` within SECONDS, resumably (runs/benchmark/<task> survives
# between calls while the machine stays warm):
#   [BENCH_ARGS="--set k=v ..."] bash experiments/gpu_benchmark.sh OUT SECONDS task [phases]
# Returns OUT/results_<task>.tgz (experiments/results/<task>, and the run's partial results under
# runs/benchmark/<task> in case a phase was cut short: unpack at the repo root), OUT/log_<task>.txt and
# OUT/denoiser_<task>.tgz (STITCH's fully trained denoiser exported as runs/benchmark/<task>/eval/stitch/denoiser/model:
# unpack at the repo root and carry runs/benchmark/<task>, and the next call loads it instead of training).
set -u
out=${1:?usage: gpu_benchmark.sh OUT SECONDS task [phases]}; budget=${2:?}; task=${3:?}; phases=${4:-}
source "$(dirname "$0")/gpu_env.sh"
gpu_name | tee "$out/device_$task.txt"
timeout -k 15 --signal=INT $(( budget + 20 )) python3 experiments/benchmark.py --task "$task" --deadline-s "$budget" \
  ${phases:+--phases "$phases"} ${BENCH_ARGS:-} > "$out/log_$task.txt" 2>&1
echo "benchmark rc=$?"
grep -v -i -E "warn|warp|^\s*$" "$out/log_$task.txt" | tail -n 40
work="runs/benchmark/$task"
tar czf "$out/results_$task.tgz" "experiments/results/$task" $(ls -d "$work"/*.json "$work"/eval/results.* \
  "$work"/eval/figures "$work"/eval/*/denoiser/train_log.jsonl 2>/dev/null)
den="$work/eval/stitch/denoiser"
finished() { python3 -c "import json, sys; sys.exit('$1' not in json.load(open('$work/eval/results.json'))['estimators'])" 2>/dev/null; }
if [ ! -d "$den/model" ] && finished stitch && python3 -m stitch_jax export-denoiser "$den" "$den" >/dev/null 2>&1; then
  tar czf "$out/denoiser_$task.tgz" "$den/model" "$den/train_log.jsonl"
fi
