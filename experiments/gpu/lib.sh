# Shared shell library of the GPU scripts in experiments/gpu/ (sourced; run from the repository root).
#
# Environment. On the GPU machine (no network there): the carried .gpu-wheels (mujoco, mujoco-mjx, brax and their
# pure-Python deps) are installed once per machine into /tmp/site, and PYTHONPATH is the working tree and
# /tmp/site. With DRY=1 (the CPU dry run of experiments/gpu/run_queue.sh): no wheels, JAX_PLATFORMS=cpu, the
# `python3` found on PATH, and `step` records each command for experiments/gpu/check_calls.py instead of running
# it. With PLAN=1 a script only prints what it has left to do (`left: ...`, see `plan_left`) and exits.
#
# Logs go to LOG_DIR/<name>.log (experiments/results/gpu/logs, packed with the results), work directories under
# RUNS_DIR (runs/).
#
# Functions:
#   device_name                   the card(s), memory and driver (one line), or "cpu (no nvidia-smi)"
#   budget_start SECONDS          start this script's time budget (capped by the queue's QUEUE_DEADLINE)
#   seconds_left                  what is left of it
#   log_to FILE / log MESSAGE     the script's log (MESSAGE goes to stdout and the log)
#   step NAME SECONDS CMD...      CMD with a time limit of min(SECONDS, seconds_left): SIGINT at the limit, KILL
#                                 15 s later; skipped (status 75) under MIN_STEP_S (30) seconds; its output goes
#                                 to the log; returns CMD's status (also in STEP_RC)
#   plan_left ITEM...             with PLAN=1: print "left: ITEM ..." ("left: none" without items) and exit 0
#   pack TGZ PATH...              tar the existing PATHs (relative to the repository root, so that the archive
#                                 unpacks there; an absolute path is stored relative to /) into TGZ; an archive
#                                 over MAX_FILE_BYTES is removed (status 1, as when there is nothing to pack)
#   export_model RUN_DIR DEST TGZ a fully trained denoiser's EMA model (`stitch_jax export-denoiser --complete`)
#                                 written to DEST and packed into TGZ
#   out_name DEFAULT              the name of this run's archives: QUEUE_ENTRY (set by the queue) or DEFAULT

MAX_FILE_BYTES=${MAX_FILE_BYTES:-16777216}  # the device tool returns files of at most 16 MiB
MIN_STEP_S=${MIN_STEP_S:-30}
STEP_LOG=/dev/null
STEP_RC=0

dry() { [ "${DRY:-0}" = 1 ]; }

# where the scripts' logs and work directories go (the dry run keeps both out of the working tree)
if dry; then
  LOG_DIR=${LOG_DIR:-${TMPDIR:-/tmp}/stitch_jax_dry/logs} RUNS_DIR=${RUNS_DIR:-${TMPDIR:-/tmp}/stitch_jax_dry/runs}
else
  LOG_DIR=${LOG_DIR:-experiments/results/gpu/logs} RUNS_DIR=${RUNS_DIR:-runs}
fi

if dry; then
  export JAX_PLATFORMS=cpu PYTHONPATH=.
else
  if [ ! -f /tmp/site/.stitch_jax_wheels ]; then
    if ls .gpu-wheels/*.whl >/dev/null 2>&1; then
      python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .gpu-wheels/*.whl \
        >/dev/null 2>&1 && touch /tmp/site/.stitch_jax_wheels || echo "lib.sh: installing .gpu-wheels failed" >&2
    else
      echo "lib.sh: no .gpu-wheels/*.whl in $(pwd): the MJX tasks need them (carry .gpu-wheels)" >&2
    fi
  fi
  export PYTHONPATH=.:/tmp/site
fi
export PYTHONUNBUFFERED=1

device_name() {
  if command -v nvidia-smi >/dev/null 2>&1; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | paste -sd ';' -
  else
    echo "cpu (no nvidia-smi)"
  fi
}

budget_start() {
  BUDGET_END=$(( $(date +%s) + $1 ))
  if [ -n "${QUEUE_DEADLINE:-}" ] && (( QUEUE_DEADLINE < BUDGET_END )); then BUDGET_END=$QUEUE_DEADLINE; fi
}

seconds_left() { echo $(( ${BUDGET_END:?budget_start was not called} - $(date +%s) )); }

log_to() {
  STEP_LOG=$1
  mkdir -p "$(dirname "$STEP_LOG")"
  : > "$STEP_LOG"
}

log() { echo "$*" | tee -a "$STEP_LOG"; }

step() {
  local name=$1 limit=$2 left
  shift 2
  left=$(seconds_left)
  (( left < limit )) && limit=$left
  if dry; then
    { printf '%s\t%s\t' "${QUEUE_ENTRY:-$(basename "$0")}" "$name"; printf '%s\x1f' "$@"; echo; } \
      >> "${CHECK_CALLS:?DRY=1 needs CHECK_CALLS, the file of recorded commands}"
    log "== $name: recorded for the check (dry run): $*"
    STEP_RC=0
    return 0
  fi
  if (( limit < MIN_STEP_S )); then
    log "== $name skipped: ${left} s left"
    STEP_RC=75
    return 75
  fi
  log "== $name ($(date -u +%T), limit ${limit} s): $*"
  local started
  started=$(date +%s)
  timeout -k 15 --signal=INT "$limit" "$@" >> "$STEP_LOG" 2>&1
  STEP_RC=$?
  log "$name rc=$STEP_RC after $(( $(date +%s) - started )) s"
  return "$STEP_RC"
}

plan_left() {
  [ "${PLAN:-0}" = 1 ] || return 0
  if (( $# )); then echo "left: $*"; else echo "left: none"; fi
  exit 0
}

pack() {
  local tgz=$1 have=() members=() path size
  shift
  for path in "$@"; do
    [ -e "$path" ] || continue
    have+=("$path")
    if [[ $path == /* ]]; then members+=(-C / "${path#/}" -C "$PWD"); else members+=("$path"); fi
  done
  if (( ${#have[@]} == 0 )); then
    log "pack $(basename "$tgz"): nothing to pack"
    return 1
  fi
  tar czf "$tgz" "${members[@]}"
  size=$(stat -c %s "$tgz")
  if (( size > MAX_FILE_BYTES )); then
    log "pack $(basename "$tgz"): $size bytes is over the $MAX_FILE_BYTES-byte file limit, removed"
    rm -f "$tgz"
    return 1
  fi
  log "pack $(basename "$tgz"): ${#have[@]} path(s), $size bytes"
}

export_model() {
  local run_dir=$1 dest=$2 tgz=$3
  if dry || [ ! -d "$run_dir" ]; then return 1; fi
  rm -rf "$dest"
  if python3 -m stitch_jax export-denoiser --complete "$run_dir" "$dest" >> "$STEP_LOG" 2>&1; then
    pack "$tgz" "$dest"
  else
    log "export $run_dir: not fully trained, not exported"
    return 1
  fi
}

out_name() { echo "${QUEUE_ENTRY:-$1}"; }
