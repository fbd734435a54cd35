#!/usr/bin/env bash
# experiments/bench/benchmark.py on one suite in one GPU call, resuming from what has landed in the repository:
#   [ESTIMATORS=a,b] [BENCH_ARGS='...'] bash experiments/gpu/benchmark.sh OUT SECONDS TASK [PHASES]
# PHASES: comma list of curve, eval, ablations, consistency (default benchmark.py's: all four on hopper, curve and
# eval elsewhere); a phase that has landed is not run again
# (experiments/gpu/landed.py says which). Results land in experiments/results/<task>/ as benchmark.py writes
# them: results.{json,md} and figures/ (eval), curve.*, ablations.*, consistency.*. The eval phase keeps the
# landed rows and runs ESTIMATORS (default: the eval config's list) beside them; the rows the runner finished in a
# call cut short land too. Another phase cut short lands its store as <phase>.partial.json, which the next call
# resumes from item by item (delete it from the repository once <phase>.json has landed). BENCH_ARGS: more
# benchmark.py arguments, space-separated (the landed check does not see them). The dataset is kept in
# RUNS_DIR/datasets, so a later call on the same warm machine resumes on the same arrays (regenerating them on a
# GPU is not bit-for-bit reproducible, and a half-trained denoiser refuses other data).
# Returns OUT/<name>.tgz (experiments/results/<task>/ and the log; unpack at the repository root) and
# OUT/<name>.model.tgz (STITCH-OPE's EMA model when fully trained in this call; unpacks to .gpu-state/<name>/).
set -u
out=${1:?usage: benchmark.sh OUT SECONDS TASK [PHASES]}; budget=${2:?}; task=${3:?}
phases=${4:-$([ "$task" = hopper ] && echo curve,eval,ablations,consistency || echo curve,eval)}
source "$(dirname "$0")/lib.sh"
results=experiments/results/$task work=$RUNS_DIR/benchmark/$task
left=$(python3 experiments/gpu/landed.py left "$task" "$phases" "${ESTIMATORS:-}") || exit 2
read -ra todo <<< "$left"
plan_left ${todo[@]+"${todo[@]}"}

name=$(out_name "benchmark_$task")
budget_start "$budget"
log_to "$LOG_DIR/$name.log"
log "device: $(device_name)"
if (( ${#todo[@]} == 0 )); then log "nothing left: $phases of $task landed"; exit 0; fi
mkdir -p "$work"
args=(--task "$task" --phases "$(IFS=,; echo "${todo[*]}")" --work "$work" --data-cache "$RUNS_DIR/datasets")
for phase in "${todo[@]}"; do
  if [ "$phase" = eval ]; then
    list=$(python3 experiments/gpu/landed.py seed-eval "$task" "${ESTIMATORS:-}" "$work/eval/results.json") || exit 2
    args+=(--set "estimators=$list")
  elif [ -f "$results/$phase.partial.json" ]; then
    cp "$results/$phase.partial.json" "$work/$phase.json"
  fi
done
read -ra extra <<< "${BENCH_ARGS:-}"
# benchmark.py starts no item in its last 90 s (an item may run past its deadline); its hard limit leaves 30 s to
# land, pack and export
deadline=$(( $(seconds_left) - 90 ))
step benchmark $(( deadline + 60 )) python3 experiments/bench/benchmark.py "${args[@]}" --deadline-s "$deadline" \
  ${extra[@]+"${extra[@]}"}
rc=$STEP_RC

for phase in "${todo[@]}"; do
  if [ "$phase" = eval ]; then  # benchmark.py copies a finished eval phase; a run cut short lands its rows here
    if [ -f "$work/eval/results.json" ] && python3 experiments/gpu/landed.py covers "$task" "$work/eval/results.json"
    then
      mkdir -p "$results"
      cp "$work/eval/results.json" "$work/eval/results.md" "$results/"
      [ -d "$work/eval/figures" ] && cp -r "$work/eval/figures" "$results/"
    fi
  elif [ -f "$results/$phase.json" ]; then
    [ -f "$results/$phase.partial.json" ] && rm "$results/$phase.partial.json" \
      && log "$phase has landed complete: delete $results/$phase.partial.json from the repository"
  elif [ -f "$work/$phase.json" ]; then
    mkdir -p "$results"
    cp "$work/$phase.json" "$results/$phase.partial.json"
  fi
done
grep -E "^\[(benchmark|eval|curve|ablation|consistency|H=)" "$STEP_LOG" | tail -n 40
pack "$out/$name.tgz" "$results" "$STEP_LOG"
export_model "$work/eval/stitch/denoiser" ".gpu-state/$name" "$out/$name.model.tgz"
exit "$rc"
