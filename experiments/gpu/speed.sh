#!/usr/bin/env bash
# Speed at hopper shapes in one GPU call, each step in its own process and time limit:
#   [SPEED_ARGS='...'] bash experiments/gpu/speed.sh OUT SECONDS [STEP ...]
# Each step lands as experiments/results/gpu/speed/<step>.json (its script's JSON: the card and versions in meta, a
# row per measurement) and is not run again once landed; a step cut short lands as <step>.partial.json.
# Steps (default: estimate ddim32 bf16 f32 tf32 train):
#   estimate  StitchOPE.estimate, DDPM over all D = 256 steps, 1 and 5 trials per call, median of 3 warm runs,
#             compile apart (experiments/bench/bench_estimate.py: 10 targets x 50 samples x T_gen 768, reference U-Net)
#   ddim32    the same with DDIM at 32 steps (eta 0)
#   bf16      the same with bfloat16 matmul operands (float32 accumulation)
#   f32       DDPM, 1 trial, jax_default_matmul_precision=float32 (full float32 matmuls)
#   tf32      DDPM, 1 trial, jax_default_matmul_precision=tensorfloat32
#   train     diffusion training steps/s at batch 128 and 1024 (experiments/bench/bench_train.py, einsum convolutions)
#   oracle    the MJX oracle, 10 policies x 200 rollouts x 768 steps (experiments/bench/bench_oracle.py)
#   xla       DDPM, 1 trial, under XLA command buffers for every op kind and with command buffers off
#             (xla_cmdbuf_all.json, xla_cmdbuf_off.json; the flags are in meta.xla_flags)
#   profile   a profiler trace of one warm DDPM estimate at T_gen 64 (OUT/<name>.profile.tgz; never "landed")
# SPEED_ARGS: more arguments for every step's script, space-separated (`--tiny`: a CPU check of the steps
# estimate, f32, tf32, train and oracle). Returns OUT/<name>.tgz (the landed JSONs and the log; unpack at the
# repository root).
set -u
out=${1:?usage: speed.sh OUT SECONDS [STEP ...]}; budget=${2:?}; shift 2
source "$(dirname "$0")/lib.sh"
(( $# )) || set -- estimate ddim32 bf16 f32 tf32 train
speed=experiments/results/gpu/speed work=$RUNS_DIR/speed
declare -A xla_flags=(
  [xla_cmdbuf_all]="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
  [xla_cmdbuf_off]="--xla_gpu_enable_command_buffer="
)
todo=()
for s in "$@"; do
  case $s in
    estimate|ddim32|bf16|f32|tf32|train|oracle) [ -f "$speed/$s.json" ] || todo+=("$s") ;;
    xla) [ -f "$speed/xla_cmdbuf_all.json" ] && [ -f "$speed/xla_cmdbuf_off.json" ] || todo+=("$s") ;;
    profile) todo+=("$s") ;;
    *) echo "speed.sh: unknown step $s (known: estimate ddim32 bf16 f32 tf32 train oracle xla profile)" >&2; exit 2 ;;
  esac
done
plan_left ${todo[@]+"${todo[@]}"}

name=$(out_name speed)
budget_start "$budget"
log_to "$LOG_DIR/$name.log"
log "device: $(device_name)"
mkdir -p "$work"
landed=() rc=0
read -ra speed_args <<< "${SPEED_ARGS:-}"
measure() {  # measure NAME LIMIT CMD...: step NAME with `--out WORK/NAME.json` appended, then land that JSON
  local label=$1 limit=$2
  shift 2
  step "$label" "$limit" "$@" ${speed_args[@]+"${speed_args[@]}"} --out "$work/$label.json"
  (( STEP_RC == 0 )) || rc=$STEP_RC
  [ -f "$work/$label.json" ] || return
  mkdir -p "$speed"
  if (( STEP_RC == 0 )); then cp "$work/$label.json" "$speed/$label.json"; landed+=("$speed/$label.json")
  else cp "$work/$label.json" "$speed/$label.partial.json"; landed+=("$speed/$label.partial.json"); fi
}
estimate=(python3 experiments/bench/bench_estimate.py --repeats 3)
for s in ${todo[@]+"${todo[@]}"}; do
  case $s in
    estimate) measure estimate 170 "${estimate[@]}" --trials 1,5 ;;
    ddim32) measure ddim32 80 "${estimate[@]}" --trials 1,5 --sampler ddim --sampler-steps 32 --eta 0 ;;
    bf16) measure bf16 170 "${estimate[@]}" --trials 1,5 --matmul-dtype bfloat16 ;;
    f32) measure f32 110 "${estimate[@]}" --trials 1 --matmul-precision float32 ;;
    tf32) measure tf32 80 "${estimate[@]}" --trials 1 --matmul-precision tensorfloat32 ;;
    train) measure train 120 python3 experiments/bench/bench_train.py --batch 128 1024 --conv einsum --block 500 --repeats 3 ;;
    oracle) measure oracle 70 python3 experiments/bench/bench_oracle.py ;;
    xla) for variant in xla_cmdbuf_all xla_cmdbuf_off; do
           measure "$variant" 90 env XLA_FLAGS="${xla_flags[$variant]}" "${estimate[@]}" --trials 1
         done ;;
    profile) step profile 90 "${estimate[@]}" --trials 1 --repeats 1 --T-gen 64 --profile "$work/profile" \
               --out "$work/profile.json"
             pack "$out/$name.profile.tgz" "$work/profile" ;;
  esac
done
grep -E "^(\| |unroll|conv=)" "$STEP_LOG" | tail -n 40
pack "$out/$name.tgz" ${landed[@]+"${landed[@]}"} "$STEP_LOG"
exit "$rc"
