#!/usr/bin/env bash
# Build MJX suites on the GPU box within one call's budget, resumably (PPO state, screening, oracle are kept in
# runs/suite-build/<task>, which survives between calls while the machine stays warm).
#   bash experiments/gpu_suites.sh OUT SECONDS task [task ...]
# A finished suite comes back as OUT/suite_<task>.tgz (unpack into stitch_jax/suites/data/); an unfinished build's state
# as OUT/state_<task>.tgz when it is under 16 MiB (put it in .gpu-state/ and carry that folder to resume on a fresh
# machine). Each task's log is OUT/log_<task>.txt.
set -u
out=${1:?usage: gpu_suites.sh OUT SECONDS task...}; budget=${2:?}; shift 2
source "$(dirname "$0")/gpu_env.sh"
gpu_name
start=$(date +%s)
for t in "$@"; do
  if [ ! -d "runs/suite-build/$t" ] && [ -f ".gpu-state/$t.tgz" ]; then
    mkdir -p runs/suite-build && tar xzf ".gpu-state/$t.tgz" -C runs/suite-build
  fi
  left=$(( budget - ($(date +%s) - start) ))
  rc=75
  if [ "$left" -gt 30 ]; then
    python3 -m stitch_jax suite --task "$t" --out runs/gpu-suites --resume --stop-after "$left" --no-progress \
      > "$out/log_$t.txt" 2>&1
    rc=$?
    grep -v -i -E "warn|warp" "$out/log_$t.txt" | tail -n 30
  fi
  echo "== $t rc=$rc after $(( $(date +%s) - start )) s"
  if [ "$rc" -eq 0 ]; then
    tar czf "$out/suite_$t.tgz" -C runs/gpu-suites "$t"
  elif [ -d "runs/suite-build/$t" ]; then
    tar czf "/tmp/state_$t.tgz" -C runs/suite-build "$t"
    size=$(stat -c %s "/tmp/state_$t.tgz"); echo "state_$t.tgz: $size bytes"
    [ "$size" -lt 16000000 ] && cp "/tmp/state_$t.tgz" "$out/"
  fi
done
