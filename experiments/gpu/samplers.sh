#!/usr/bin/env bash
# STITCH-OPE's accuracy and seconds per reverse-process sampler on one suite (experiments/sweeps/sampler_sweep.py) in one
# GPU call:
#   [SETS='KEY=VALUE ...'] bash experiments/gpu/samplers.sh OUT SECONDS TASK SAMPLERS
# SAMPLERS: sampler_sweep's --samplers (e.g. ddpm,ddim:64,ddim:32). The eval config's STITCH-OPE (seed 0 on the
# suite's own dataset, its 5 trials, unless SETS, space-separated --set overrides, say otherwise) is fitted once,
# training its denoiser in this call, and every sampler estimates with it: metrics, compile seconds and the median
# of the scored run and 2 more warm runs. Lands as experiments/results/<task>/sampler_sweep.json (written after
# every sampler; sampler_sweep.partial.json when cut short) and is not run again once landed.
# Returns OUT/<name>.tgz (the JSON and the log; unpack at the repository root) and OUT/<name>.model.tgz (the EMA
# model of the denoiser; unpacks to .gpu-state/<name>/).
set -u
out=${1:?usage: samplers.sh OUT SECONDS TASK SAMPLERS}; budget=${2:?}; task=${3:?}; samplers=${4:?}
source "$(dirname "$0")/lib.sh"
results=experiments/results/$task work=$RUNS_DIR/samplers/$task
if [ -f "$results/sampler_sweep.json" ]; then plan_left; else plan_left "$samplers"; fi

name=$(out_name "samplers_$task")
budget_start "$budget"
log_to "$LOG_DIR/$name.log"
log "device: $(device_name)"
if [ -f "$results/sampler_sweep.json" ]; then log "nothing left: $results/sampler_sweep.json has landed"; exit 0; fi
args=(--task "$task" --samplers "$samplers" --repeats 2 --no-progress --out "$work")
read -ra sets <<< "${SETS:-}"
for assignment in ${sets[@]+"${sets[@]}"}; do args+=(--set "$assignment"); done
step sampler_sweep $(( $(seconds_left) - 30 )) python3 experiments/sweeps/sampler_sweep.py "${args[@]}"
rc=$STEP_RC
landed=()
if [ -f "$work/sampler_sweep.json" ]; then
  mkdir -p "$results"
  target=$results/sampler_sweep.json
  (( rc == 0 )) || target=$results/sampler_sweep.partial.json
  cp "$work/sampler_sweep.json" "$target"
  landed+=("$target")
fi
grep -E "^\| " "$STEP_LOG" | tail -n 12
pack "$out/$name.tgz" ${landed[@]+"${landed[@]}"} "$STEP_LOG"
export_model "$work/stitch/denoiser" ".gpu-state/$name" "$out/$name.model.tgz"
exit "$rc"
