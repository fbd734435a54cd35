#!/usr/bin/env bash
# The GPU measurement queue (experiments/gpu/QUEUE.md) in one device call, from the repository root:
#   bash experiments/gpu/run_queue.sh OUT SECONDS [ENTRY ...]          (carry .gpu-wheels)
# Goes down the queue in order and runs each entry that is not done and whose estimated seconds fit in what is
# left of SECONDS; an entry that does not fit is passed over for a later, shorter one. ENTRY names restrict the
# run to those entries. An entry is done when its command, run with PLAN=1, prints `left: none`: its scripts find
# every result of it in the working tree (committed). An entry runs as `bash -c RUN` with OUT, LIMIT (its seconds),
# QUEUE_ENTRY (its name) and QUEUE_DEADLINE (the end of the call, which caps every step's time limit) set.
# OUT gets, per entry that ran, <entry>.tgz (its results at their repository paths and its log; unpack at the
# repository root) and <entry>[.<setting>].model.tgz (trained denoisers, while the 8-file limit allows: the first
# entries' are kept), plus manifest.json (per entry: status, what its plan had left, rc, seconds, estimate, limit,
# files; the card, the tree id, the files dropped) and queue.log (this log, with the last lines of every entry).
# Past 8 files, the last entries' models are dropped first, then the last archives bundled into more_entries.tar.
# QUEUE=FILE reads another queue file. Exit status 1 when an entry that ran exited non-zero.
#
# DRY=1 is the CPU dry run (JAX_PLATFORMS=cpu, python3 from PATH): every entry of the queue runs, with no budget,
# whether done or not; its scripts run as on the GPU, but each step's command is recorded instead of run, and
# experiments/gpu/check_calls.py then checks every recorded command with the scripts' own argument parsers and
# the eval configs' checks. Exit status 1 when an entry or a check failed.
set -u
out=${1:?usage: run_queue.sh OUT SECONDS [ENTRY ...]}; total=${2:?usage: run_queue.sh OUT SECONDS [ENTRY ...]}
shift 2
only=("$@")
started=$(date +%s)  # SECONDS counts from here, the wheels' installation included
mkdir -p "$out" && out=$(cd "$out" && pwd) || exit 2
queue=$(realpath "${QUEUE:-$(dirname "$0")/QUEUE.md}") || exit 2
cd "$(dirname "$0")/../.." || exit 2
if [ "${DRY:-0}" = 1 ]; then
  dry_dir=$(mktemp -d)
  trap 'rm -rf "$dry_dir"' EXIT
  export LOG_DIR=$dry_dir/logs RUNS_DIR=$dry_dir/runs CHECK_CALLS=$dry_dir/calls.tsv
  : > "$CHECK_CALLS"
fi
source experiments/gpu/lib.sh
MAX_FILES=8
export QUEUE_DEADLINE=$(( started + total - 15 ))  # the last 15 s: the manifest and the file limits
STEP_LOG=$out/queue.log
: > "$STEP_LOG"

entries=$(awk -v queue="$queue" '
  function fail(msg) { print queue ": " msg > "/dev/stderr"; bad = 1 }
  /^```queue[[:space:]]*$/ { inside = 1; name = ""; seconds = ""; run = ""; start = NR; next }
  inside && /^```/ {
    inside = 0
    if (name !~ /^[A-Za-z0-9._-]+$/) fail("the entry at line " start " needs a name of letters, digits, . _ -")
    else if (name in seen) fail("entry " name " twice")
    if (seconds !~ /^[0-9]+$/ || seconds + 0 > 540) fail("entry " name " needs seconds, at most 540 (9 minutes)")
    if (run == "") fail("entry " name " has no run line")
    seen[name] = 1
    print name "\t" seconds "\t" run
    next
  }
  inside && /^name: /    { name = substr($0, 7) }
  inside && /^seconds: / { seconds = substr($0, 10) }
  inside && /^run: /     { run = substr($0, 6) }
  END { if (inside) fail("unclosed queue block at line " start); exit bad }
' "$queue") || exit 2
for name in ${only[@]+"${only[@]}"}; do
  grep -q "^$name	" <<< "$entries" || { echo "run_queue.sh: no queue entry $name" >&2; exit 2; }
done

# The tree that runs, as a git tree id of the files git tracks or does not ignore: the device machine's copy of the
# working tree need not carry the commit it came from, so the id is compared with `git rev-parse <commit>^{tree}`.
commit=$(index=$(mktemp -u) && GIT_INDEX_FILE=$index git add -A . 2>/dev/null && GIT_INDEX_FILE=$index git write-tree \
  2>/dev/null | cut -c1-12; rm -f "$index") || true
commit=${commit:-unknown}
device=$(device_name)
log "queue: $(date -u +%Y-%m-%dT%H:%M:%SZ), $total s, tree $commit, device: $device$(dry && echo ', DRY RUN')"
rows=$(mktemp)
failed=0 produced=()  # produced: the files the entries wrote, in queue order
while IFS=$'\t' read -r name estimate run; do
  [ -n "$name" ] || continue
  if (( ${#only[@]} )) && [[ " ${only[*]} " != *" $name "* ]]; then continue; fi
  plan=$(PLAN=1 OUT=$out LIMIT=$estimate QUEUE_ENTRY=$name bash -c "$run" 2>&1 < /dev/null)
  plan_rc=$?
  todo=$(grep -m1 '^left: ' <<< "$plan")
  todo=${todo#left: }
  status=ran rc= seconds= limit= files=
  if (( plan_rc != 0 )) || [ -z "$todo" ]; then
    status="plan failed"; rc=$plan_rc; failed=1
    log "== $name: its plan failed (rc $plan_rc): $(tail -n 3 <<< "$plan")"
  elif [ "$todo" = none ] && ! dry; then
    status=done
    log "== $name: done (every result has landed)"
  else
    left=$(( QUEUE_DEADLINE - $(date +%s) ))
    limit=$estimate
    if ! dry && (( estimate > left )); then
      status="no time"; limit=
      log "== $name: needs ~$estimate s, $left s left: passed over"
    else
      before=$(ls "$out")
      entry_started=$(date +%s)
      log "== $name ($(date -u +%T), limit $limit s): left $todo"
      backstop=$(( limit + 60 ))  # the entry's own steps stop earlier
      if ! dry && (( left + 10 < backstop )); then backstop=$(( left + 10 )); fi
      OUT=$out LIMIT=$limit QUEUE_ENTRY=$name timeout -k 10 "$backstop" bash -c "$run" > "$out/.$name.stdout" 2>&1 \
        < /dev/null
      rc=$?
      seconds=$(( $(date +%s) - entry_started ))
      mapfile -t new_files < <(comm -13 <(echo "$before") <(ls "$out"))
      produced+=(${new_files[@]+"${new_files[@]}"})
      files=${new_files[*]}
      tail -n 30 "$out/.$name.stdout" >> "$STEP_LOG"
      rm -f "$out/.$name.stdout"
      log "== $name rc=$rc after $seconds s: ${files:-no files}"
      (( rc == 0 )) || failed=1
    fi
  fi
  printf '%s\t%s\t%s\t%s\t%s\t%s\t%s\t%s\n' "$name" "$status" "$todo" "$rc" "$seconds" "$estimate" "$limit" \
    "$files" >> "$rows"
done <<< "$entries"

check=
if dry; then
  python3 experiments/gpu/check_calls.py "$CHECK_CALLS" >> "$STEP_LOG" 2>&1
  check_rc=$?
  check=$(tail -n 1 "$STEP_LOG")
  grep -E "^(FAILED|    )" "$STEP_LOG"
  log "check: $check (rc $check_rc)"
  (( check_rc == 0 )) || failed=1
fi

# the device tool's limits on what comes back: plain files with names of letters, digits and . _ -; at most 8
dropped=()
for path in "$out"/* "$out"/.[!.]*; do
  [ -e "$path" ] || continue
  base=$(basename "$path")
  if [ ! -f "$path" ] || [[ ! $base =~ ^[A-Za-z0-9._-]+$ ]]; then rm -rf "$path"; dropped+=("$base (not a plain file with a plain name)"); fi
done
models=()
for file in ${produced[@]+"${produced[@]}"}; do [[ $file == *.model.tgz && -f $out/$file ]] && models+=("$file"); done
while (( $(ls "$out" | wc -l) + 1 > MAX_FILES )) && (( ${#models[@]} )); do  # + 1: the manifest
  last=${models[-1]}
  unset 'models[-1]'
  rm -f "$out/$last"
  dropped+=("$last (over the $MAX_FILES-file limit)")
done
archives=()
for file in ${produced[@]+"${produced[@]}"}; do [ -f "$out/$file" ] && archives+=("$file"); done
if (( ${#archives[@]} + 2 > MAX_FILES )); then  # more entries than files: the last ones go into one tar
  bundled=("${archives[@]:MAX_FILES - 3}")
  tar cf "$out/more_entries.tar" -C "$out" "${bundled[@]}" && (cd "$out" && rm -f "${bundled[@]}")
  size=$(stat -c %s "$out/more_entries.tar")
  log "bundled ${bundled[*]} into more_entries.tar ($size bytes$( (( size > MAX_FILE_BYTES )) && echo ': over the file limit, it will not come back'))"
fi
for item in ${dropped[@]+"${dropped[@]}"}; do log "dropped $item"; done

python3 - "$out/manifest.json" "$rows" "$device" "$commit" "$total" "$(( $(date +%s) - started ))" \
  "$(dry && echo 1 || echo 0)" "$check" ${dropped[@]+"${dropped[@]}"} <<'EOF'
import json, sys, time
path, rows, device, commit, total, used, dry, check, *dropped = sys.argv[1:]
fields = ("entry", "status", "left", "rc", "seconds", "estimate_s", "limit_s", "files")
entries = []
for line in open(rows):
    row = dict(zip(fields, line.rstrip("\n").split("\t")))
    for key in ("rc", "seconds", "estimate_s", "limit_s"):
        row[key] = int(row[key]) if row[key] else None
    row["files"] = row["files"].split()
    entries.append(row)
manifest = dict(date=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), device=device, tree=commit,
                budget_s=int(total), used_s=int(used), dry_run=dry == "1", entries=entries, dropped=dropped)
if dry == "1":
    manifest["check"] = check
json.dump(manifest, open(path, "w"), indent=1)
EOF
rm -f "$rows"
exit "$failed"
