#!/usr/bin/env bash
# The accuracy switches against the eval config on a suite's tuning run, STITCH-OPE only, in one GPU call:
#   bash experiments/gpu/switches.sh OUT SECONDS TASK [SEED [DATASET_SEED]]          (default 1 1)
# experiments/gpu/sweep.sh with the settings below and one shared denoiser (the first setting trains it, the others
# load it); they land in experiments/results/diagnosis/switches_<task>_s<seed>_d<dataset_seed>/ (see sweep.sh).
set -u
out=${1:?usage: switches.sh OUT SECONDS TASK [SEED [DATASET_SEED]]}; budget=${2:?}; task=${3:?}
seed=${4:-1} dseed=${5:-1}
SEED=$seed DSEED=$dseed SHARE=1 exec bash "$(dirname "$0")/sweep.sh" "$out" "$budget" "$task" \
  "switches_${task}_s${seed}_d${dseed}" \
  "default" \
  "reference_sampler|fit.stitch.sampler={}" \
  "action_scale_1.0|fit.stitch.guidance.action_scale=1.0" \
  "unguided|fit.stitch.guidance.k_guide=0" \
  "no_negative_guidance|fit.stitch.guidance.use_neg_grad=false" \
  "action_scale_0.25|fit.stitch.guidance.action_scale=0.25" \
  "reconstruction_0.3|fit.stitch.guidance.reconstruction_scale=0.3|fit.stitch.sampler={}" \
  "unguided+reference_sampler|fit.stitch.guidance.k_guide=0|fit.stitch.sampler={}"
