#!/usr/bin/env bash
# The evaluation runner under named settings of one suite (experiments/sweeps/switch_sweep.py) in one GPU call:
#   [SEED=1] [DSEED=1] [SHARE=1] [ESTIMATORS=stitch] [SETS='KEY=VALUE ...'] [LAND=DIR] \
#     bash experiments/gpu/sweep.sh OUT SECONDS TASK NAME 'SETTING' ...
# SETTING: 'NAME|KEY=VALUE|...' (switch_sweep's --setting). SEED and DSEED: the run seed and dataset_seed of every
# setting (default 1 and 1, the tuning run on another behavior dataset; DSEED=null is the suite's own dataset);
# SHARE=1: each distinct denoiser is trained once, by the first setting that needs it; SETS: --set overrides
# common to every setting, space-separated; ESTIMATORS: comma list (default stitch). The dataset is kept in
# RUNS_DIR/datasets for later calls on the same warm machine.
# Settings whose results have landed in LAND (default experiments/results/diagnosis/NAME) are not run again. The
# others land there as they finish (LAND/<setting>/results.{json,md}, figures/, their rows appended to
# LAND/sweep.md; a FAILED setting lands its row only), so a call cut short keeps the settings it finished.
# Returns OUT/<name>.tgz (what landed and the log; unpack at the repository root) and, per STITCH-OPE denoiser
# fully trained in this call, OUT/<name>.<setting>.model.tgz (its EMA model; unpacks to .gpu-state/<name>.<setting>/).
# Exit status: switch_sweep's, or 3 when it finished but a setting FAILED.
set -u
out=${1:?usage: sweep.sh OUT SECONDS TASK NAME SETTING...}; budget=${2:?}; task=${3:?}; sweep=${4:?}; shift 4
(( $# )) || { echo "sweep.sh: no SETTING given" >&2; exit 2; }
source "$(dirname "$0")/lib.sh"
land=${LAND:-experiments/results/diagnosis/$sweep} root=$RUNS_DIR/sweeps/$sweep
todo=() left=()
for setting in "$@"; do
  read -r label <<< "${setting%%|*}"
  [ -f "$land/$label/results.json" ] && continue
  todo+=("$setting") left+=("$label")
done
plan_left ${left[@]+"${left[@]}"}

name=$(out_name "sweep_$sweep")
budget_start "$budget"
log_to "$LOG_DIR/$name.log"
log "device: $(device_name)"
if (( ${#todo[@]} == 0 )); then log "nothing left: every setting of $sweep has landed in $land"; exit 0; fi
args=(--task "$task" --set seed="${SEED:-1}" --set dataset_seed="${DSEED:-1}" --out "$root" --no-progress
      --data-cache "$RUNS_DIR/datasets")
[ "${SHARE:-0}" = 1 ] && args+=(--share-denoiser)
read -ra sets <<< "${SETS:-}"
for assignment in ${sets[@]+"${sets[@]}"}; do args+=(--set "$assignment"); done
# the estimators last, after SETS (e.g. DWM alone needs its own fit.dwm.diffusion first)
args+=(--set "estimators=[\"$(sed 's/,/","/g' <<< "${ESTIMATORS:-stitch}")\"]")
for setting in "${todo[@]}"; do args+=(--setting "$setting"); done
step sweep $(( $(seconds_left) - 30 )) python3 experiments/sweeps/switch_sweep.py "${args[@]}"
rc=$STEP_RC

landed=() failed=0
for label in "${left[@]}"; do
  rows=$(awk -v p="| $label " 'index($0, p) == 1' "$root/sweep.md" 2>/dev/null)
  [ -n "$rows" ] || continue
  if [[ $rows == "| $label FAILED"* ]]; then
    failed=1
  else
    mkdir -p "$land/$label"
    cp "$root/$label/results.json" "$root/$label/results.md" "$land/$label/"
    [ -d "$root/$label/figures" ] && cp -r "$root/$label/figures" "$land/$label/"
    landed+=("$land/$label")
  fi
  mkdir -p "$land"
  printf '%s\n' "$rows" >> "$land/sweep.md"
  log "landed $label: $rows"
done
pack "$out/$name.tgz" ${landed[@]+"${landed[@]}"} "$land/sweep.md" "$STEP_LOG"
for label in "${left[@]}"; do
  export_model "$root/$label/stitch/denoiser" ".gpu-state/$name.$label" "$out/$name.$label.model.tgz"
done
(( rc == 0 && failed )) && rc=3
exit "$rc"
