#!/usr/bin/env bash
# Build MJX suites in one GPU call, resumably (`python3 -m stitch_jax suite --resume --stop-after`: PPO / SAC state,
# screening and oracle are kept in runs/suite-build/<task>):
#   bash experiments/gpu/suites.sh OUT SECONDS TASK [TASK ...]
# A finished suite lands in experiments/suite/<task>/ and comes back as OUT/suite_<task>.tgz (unpack at the
# repository root). An unfinished build's state comes back as OUT/state_<task>.tgz when it is under the file
# limit: unpacked at the repository root it is runs/suite-build/<task>; carry runs/suite-build to resume it on a
# fresh machine.
set -u
out=${1:?usage: suites.sh OUT SECONDS TASK...}; budget=${2:?}; shift 2
source "$(dirname "$0")/lib.sh"
plan_left "$@"

budget_start "$budget"
log_to "$LOG_DIR/suites.log"
log "device: $(device_name)"
rc=0
for task in "$@"; do
  step "suite_$task" "$(seconds_left)" python3 -m stitch_jax suite --task "$task" --out "$RUNS_DIR/gpu-suites" \
    --resume --stop-after "$(( $(seconds_left) - 30 ))" --no-progress
  (( STEP_RC == 0 )) || rc=$STEP_RC
  if (( STEP_RC == 0 )) && ! dry; then
    rm -rf "experiments/suite/$task" && cp -r "$RUNS_DIR/gpu-suites/$task" "experiments/suite/$task"
    pack "$out/suite_$task.tgz" "experiments/suite/$task"
  else
    pack "$out/state_$task.tgz" "runs/suite-build/$task"
  fi
done
pack "$out/suites_log.tgz" "$STEP_LOG"
exit "$rc"
