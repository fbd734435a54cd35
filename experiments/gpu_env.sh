# Sourced by the experiments/gpu_*.sh scripts on the GPU machine: installs the carried .gpu-wheels (mujoco,
# mujoco-mjx, brax and their pure-Python deps; no network there) into /tmp/site, puts the working tree and /tmp/site
# on PYTHONPATH, and defines `gpu_name` (the card, its memory and the driver, one CSV line).
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .gpu-wheels/*.whl >/dev/null 2>&1
export PYTHONPATH=.:/tmp/site PYTHONUNBUFFERED=1

gpu_name() {
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
}
