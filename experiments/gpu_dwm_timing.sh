#!/usr/bin/env bash
# One short GPU-machine call for issue 10's missing numbers: DWM's fit and estimate seconds at hopper sizes (the
# hopper eval config's DWM: 50 rollouts, learned reward ensemble, 5 trials of 10 targets, horizon 768) when there is
# no time to train STITCH-OPE's 60k-step window model: DWM trains the same-shaped model (denoisers/
# hopper.json) for only STEPS steps. Its timings (compile, estimate; fit less the denoiser's train_s) do not depend
# on how long the model trained; its metrics do, so they are not a result.
#   bash experiments/gpu_dwm_timing.sh OUT [STEPS] [SECONDS]          (carry .gpu-wheels)
set -u
out=${1:?usage: gpu_dwm_timing.sh OUT [STEPS] [SECONDS]}; steps=${2:-3000}; limit=${3:-200}
source "$(dirname "$0")/gpu_env.sh"
gpu_name | tee "$out/device.txt"
timeout -k 5 "$limit" python3 -m stitch_jax evaluate --task hopper --estimators dwm --trials 5 --no-progress \
  --set fit.dwm.diffusion=denoisers/hopper.json \
  --set "fit.dwm.diffusion_overrides={\"steps\":$steps,\"checkpoint_every\":0}" --out "$out/dwm" > "$out/dwm.log" 2>&1
echo "rc=$?"; grep "\[eval\]" "$out/dwm.log" | tail -n 3
rm -rf "$out/dwm/dwm"
