#!/usr/bin/env bash
# One GPU-machine call of the issue-12 accuracy switches (against the eval config, whose MJX sampler clips x̂₀) on a
# suite: `experiments/switch_sweep.py --share-denoiser`, STITCH-OPE only, on a tuning run (default seed 1 and
# dataset_seed 1: another behavior dataset of the suite and other denoiser and sampling keys; the benchmark reports
# seed 0 on the suite's own dataset). The dataset is regenerated once; the first setting trains the eval config's
# denoiser and the others load it. Each setting's run dir is kept, so a call cut short keeps the settings it finished:
#   bash experiments/gpu_switches.sh OUT SECONDS task [seed [dataset_seed]]
# Returns OUT/switches_<task>.tgz (runs/switches/<task>_s<seed>_d<dataset_seed>/*/results.{json,md} and sweep.md;
# unpack at the repo root), OUT/log_<task>.txt and OUT/denoiser_<task>_s<seed>_d<dataset_seed>.tgz (the trained
# denoiser's EMA model once fully trained, `stitch_jax export-denoiser --complete`; unpacked at the repo root it
# lands in .gpu-state/, and a later call that carries .gpu-state loads it instead of training).
set -u
out=${1:?usage: gpu_switches.sh OUT SECONDS task [seed [dataset_seed]]}; budget=${2:?}; task=${3:?}
seed=${4:-1}; dseed=${5:-1}
source "$(dirname "$0")/gpu_env.sh"
gpu_name | tee "$out/device_$task.txt"
tag="${task}_s${seed}_d${dseed}"; root="runs/switches/$tag"; exported=".gpu-state/denoiser_$tag"
common=(--task "$task" --estimators stitch --set seed="$seed" --set dataset_seed="$dseed" --out "$root" --no-progress)
[ -d "$exported/model" ] && common+=(--set fit.stitch.diffusion="$exported" --set "fit.stitch.diffusion_overrides={}")
settings=(
  "default"
  "reference_sampler|fit.stitch.sampler={}"
  "action_scale_1.0|fit.stitch.guidance.action_scale=1.0"
  "unguided|fit.stitch.guidance.k_guide=0"
  "guide_x0|fit.stitch.guidance.guide_x0=true"
  "no_negative_guidance|fit.stitch.guidance.use_neg_grad=false"
  "action_scale_0.25|fit.stitch.guidance.action_scale=0.25"
  "reconstruction_0.3|fit.stitch.guidance.reconstruction_scale=0.3|fit.stitch.sampler={}"
  "unguided+reference_sampler|fit.stitch.guidance.k_guide=0|fit.stitch.sampler={}"
)
args=(); for s in "${settings[@]}"; do args+=(--setting "$s"); done
timeout -k 10 --signal=INT "$budget" python3 experiments/switch_sweep.py "${common[@]}" --share-denoiser "${args[@]}" \
  > "$out/log_$task.txt" 2>&1
echo "switch_sweep rc=$?"
grep -E "^(==|\| )" "$out/log_$task.txt"
tar czf "$out/switches_$task.tgz" $(ls "$root"/*/results.* "$root"/sweep.md 2>/dev/null)
den="$root/default/stitch/denoiser"
if [ ! -d "$exported/model" ] \
    && python3 -m stitch_jax export-denoiser --complete "$den" "$exported" >/dev/null 2>&1; then
  tar czf "$out/denoiser_$tag.tgz" "$exported"
fi
