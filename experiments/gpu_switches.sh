#!/usr/bin/env bash
# One GPU-machine call of the issue-12 accuracy switches (against the eval config, whose MJX sampler clips x̂₀) on a
# suite, with the evaluation runner, STITCH-OPE only, on the tuning run seed (default 1: the same dataset, other
# denoiser and sampling keys; the benchmark reports seed 0). The first setting trains the eval config's
# denoiser; the others load it. Each setting's run dir is kept, so a call cut short keeps the settings it finished:
#   bash experiments/gpu_switches.sh OUT SECONDS task [seed]
# Returns OUT/switches_<task>.tgz (runs/switches/<task>/*/results.{json,md}; unpack at the repo root),
# OUT/switches_<task>.md (one row per setting) and OUT/denoiser_<task>_s<seed>.tgz (the trained denoiser's EMA model,
# `stitch_jax export-denoiser`; unpacked at the repo root it lands in .gpu-state/, and a later call that carries
# .gpu-state loads it instead of training).
set -u
out=${1:?usage: gpu_switches.sh OUT SECONDS task [seed]}; budget=${2:?}; task=${3:?}; seed=${4:-1}
source "$(dirname "$0")/gpu_env.sh"
gpu_name | tee "$out/device_$task.txt"
root="runs/switches/$task"; denoiser="$root/default/stitch/denoiser"; end=$(( SECONDS + budget ))
exported=".gpu-state/denoiser_${task}_s${seed}"
[ -d "$exported/model" ] && denoiser=$exported
settings=(
  "default|"
  "reference_sampler|--set fit.stitch.sampler={}"
  "guide_x0|--set fit.stitch.guidance.guide_x0=true"
  "unguided|--set fit.stitch.guidance.k_guide=0"
  "unguided+reference_sampler|--set fit.stitch.guidance.k_guide=0 --set fit.stitch.sampler={}"
  "reconstruction_0.3|--set fit.stitch.sampler={} --set fit.stitch.guidance.reconstruction_scale=0.3"
)
for entry in "${settings[@]}"; do
  name=${entry%%|*}; args=${entry#*|}; left=$(( end - SECONDS ))
  [ "$left" -lt 60 ] && { echo "stopping before $name: ${left}s left"; break; }
  reuse=""; [ "$name" != default ] || [ "$denoiser" = "$exported" ] && reuse="--set fit.stitch.diffusion=$denoiser --set fit.stitch.diffusion_overrides={}"
  echo "== $name (${left}s left)"
  # shellcheck disable=SC2086
  timeout -k 10 --signal=INT "$left" python3 -m stitch_jax evaluate --task "$task" --estimators stitch --resume \
    --set seed="$seed" $reuse $args --out "$root/$name" >> "$out/log_$task.txt" 2>&1
  grep "^| stitch" "$root/$name/results.md" 2>/dev/null | sed "s/^| stitch/| $name/" | tee -a "$out/switches_$task.md"
done
tar czf "$out/switches_$task.tgz" $(ls "$root"/*/results.* 2>/dev/null)
if [ "$denoiser" != "$exported" ] && grep -q "^| stitch" "$root/default/results.md" 2>/dev/null && python3 -m stitch_jax export-denoiser "$denoiser" "$exported" >/dev/null 2>&1; then
  tar czf "$out/denoiser_${task}_s${seed}.tgz" "$exported"
fi
