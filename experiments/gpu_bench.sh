#!/usr/bin/env bash
# One GPU-machine call for the BENCHMARKS.md numbers: diffusion training throughput, StitchOPE.estimate at hopper
# shapes, and the MJX oracle. Run from the repo root on the GPU box with .gpu-wheels carried:
#   bash experiments/gpu_bench.sh "$OUT"
# Each benchmark writes its JSON (and log) under OUT as it goes, so a run cut short keeps what finished.
set -u
out=${1:?usage: gpu_bench.sh OUT_DIR}
source "$(dirname "$0")/gpu_env.sh"
gpu_name | tee "$out/device.txt"
python3 -c "import jax, flax, optax; print('jax', jax.__version__, 'flax', flax.__version__, 'optax', optax.__version__, jax.devices())" | tee -a "$out/device.txt"
date -u +%Y-%m-%dT%H:%M:%SZ | tee -a "$out/device.txt"
timeout "${TRAIN_S:-170}" python3 experiments/bench_train.py --conv einsum lax --batch 128 1024 --repeats 3 \
  --out "$out/bench_train.json" > "$out/bench_train.log" 2>&1; echo "bench_train rc=$?"
timeout "${ORACLE_S:-100}" python3 experiments/bench_oracle.py --out "$out/bench_oracle.json" \
  > "$out/bench_oracle.log" 2>&1; echo "bench_oracle rc=$?"
timeout "${ESTIMATE_S:-300}" python3 experiments/bench_estimate.py --out "$out/bench_estimate.json" \
  > "$out/bench_estimate.log" 2>&1; echo "bench_estimate rc=$?"
for f in bench_train bench_oracle bench_estimate; do echo "== $f"; tail -n 15 "$out/$f.log"; done
