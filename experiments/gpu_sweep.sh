#!/usr/bin/env bash
# One GPU-machine call of `experiments/switch_sweep.py` with the settings given on the command line (STITCH-OPE only,
# the eval config's sampling sizes, the tuning run: seed 1 and dataset_seed 1 unless SEED / DSEED say otherwise);
# each setting trains its own denoiser unless SHARE=1. A call cut short keeps the settings it finished:
#   [SEED=1] [DSEED=1] [SHARE=1] [SETS='KEY=VALUE ...'] bash experiments/gpu_sweep.sh OUT SECONDS task NAME 'SETTING' ...
# (SETS: common --set overrides, space-separated, for every setting)
# Returns OUT/sweep_<NAME>.tgz (runs/sweeps/<NAME>/*/results.{json,md} and sweep.md; unpack at the repo root) and
# OUT/log_<NAME>.txt.
set -u
out=${1:?usage: gpu_sweep.sh OUT SECONDS task NAME SETTING...}; budget=${2:?}; task=${3:?}; name=${4:?}; shift 4
source "$(dirname "$0")/gpu_env.sh"
gpu_name | tee "$out/device_$name.txt"
root="runs/sweeps/$name"
args=(--task "$task" --estimators stitch --set seed="${SEED:-1}" --set dataset_seed="${DSEED:-1}" --out "$root"
      --no-progress)
[ "${SHARE:-0}" = 1 ] && args+=(--share-denoiser)
for a in ${SETS:-}; do args+=(--set "$a"); done
for s in "$@"; do args+=(--setting "$s"); done
timeout -k 10 --signal=INT "$budget" python3 experiments/switch_sweep.py "${args[@]}" > "$out/log_$name.txt" 2>&1
echo "switch_sweep rc=$?"
grep -E "^(==|\| )" "$out/log_$name.txt"
tar czf "$out/sweep_$name.tgz" $(ls "$root"/*/results.* "$root"/sweep.md 2>/dev/null)
