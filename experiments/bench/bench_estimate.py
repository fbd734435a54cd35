"""Benchmark `StitchOPE.estimate` at hopper shapes: compile time, and the median of warm runs.

Setup (the issue's performance target): S = 11, A = 3, window T = 8, D = 256 denoising steps, the reference
U-Net (dim 32, dim_mults (1, 2, 4, 8)) with random-init weights, a near-identity normaliser, 10 target
GaussianPolicy (256, 256) × 50 samples × T_gen 768 (110 chunks × 256 steps = 28,160 sequential U-Net calls),
D4RL guidance with negative guidance (autodiff scores of the target and behavior policies), hopper's
termination predicate, a 5-member reward-model ensemble. 1 trial and 5 trials, each in one call. Timings are of
`estimate` (including the device→host copy of the values) after `compile`, so every timed run is warm.

    PYTHONPATH=.:/tmp/site python3 experiments/bench/bench_estimate.py --out $OUT/bench_estimate.json
    JAX_PLATFORMS=cpu .venv/bin/python experiments/bench/bench_estimate.py --tiny --out /tmp/bench_tiny.json

Variants: `--unroll 1,4` (unroll of the denoising scan), `--matmul-precision` (jax_default_matmul_precision),
`--score-mode reference` (the official code's unit-Gaussian scores: no backward pass), `--sampler ddim
--sampler-steps 32 --eta 0` (the fewer-step DDIM sampler: 32 denoiser calls per chunk instead of D),
`--matmul-dtype bfloat16` (the denoiser's matmuls on bfloat16 operands with float32 accumulation,
`SamplerConfig.matmul_dtype`). Results are
written to --out after every measurement, so a run cut short keeps what it finished.

`--profile DIR` writes a jax profiler trace of one more warm `estimate` per setting, after its timed runs (so
the timings are unaffected), into DIR/unroll<u>_trials<k>/ (open it with TensorBoard's profile plugin or
Perfetto: `plugins/profile/<run>/*.xplane.pb` / `*.trace.json.gz`).
"""

import argparse
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax import devices
from stitch_jax.data.transitions import Transitions
from stitch_jax.data.normalize import Normalizer
from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.sampler import METHODS, SamplerConfig
from stitch_jax.diffusion.unet import COMPUTE_DTYPES
from stitch_jax.diffusion.schedule import cosine_schedule
from stitch_jax.diffusion.stitching import num_chunks
from stitch_jax.diffusion.train import TrainedDiffusion, make_model
from stitch_jax.envs.mjx_tasks import hopper_is_terminal
from stitch_jax.estimators.stitch import StitchOPE
from stitch_jax.policies.gaussian import GaussianPolicy
from stitch_jax.reward import RewardModel

S, A = 11, 3


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="JSON output path (a markdown table is printed)")
    p.add_argument("--tiny", action="store_true", help="CPU smoke run: tiny U-Net, D=8, 2 policies × 4 samples")
    p.add_argument("--policies", type=int, default=None)
    p.add_argument("--samples", type=int, default=None)
    p.add_argument("--T-gen", dest="T_gen", type=int, default=None)
    p.add_argument("--trials", default="1,5", help="comma-separated trial counts, each one call")
    p.add_argument("--repeats", type=int, default=3, help="timed warm runs per setting (median reported)")
    p.add_argument("--unroll", default="1", help="comma-separated unroll values of the denoising scan")
    p.add_argument("--score-mode", default="autodiff", choices=("autodiff", "reference"))
    p.add_argument("--matmul-precision", default=None, help="e.g. default, high, highest")
    p.add_argument("--sampler", default="ddpm", choices=METHODS, help="reverse process (default: DDPM, all D steps)")
    p.add_argument("--sampler-steps", type=int, default=None, help="DDIM steps K (default: all D)")
    p.add_argument("--eta", type=float, default=0.0, help="DDIM noise scale in [0, 1]")
    p.add_argument("--matmul-dtype", default="float32", choices=COMPUTE_DTYPES,
                   help="operand type of the denoiser's matmuls while sampling (SamplerConfig.matmul_dtype)")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="write a jax profiler trace of one extra warm estimate per setting under DIR")
    return p.parse_args(argv)


def check(argv=None) -> list:
    """`argv` parsed and validated as `main` does, without running anything (no eval configs: returns [])."""
    args = parse_args(argv)
    if not all(k.strip().isdigit() for k in f"{args.trials},{args.unroll}".split(",")):
        raise ValueError(f"--trials and --unroll take comma-separated ints, got {args.trials!r} and {args.unroll!r}")
    SamplerConfig(method=args.sampler, steps=args.sampler_steps, eta=args.eta,
                  matmul_dtype=args.matmul_dtype).n_steps(8 if args.tiny else 256)
    if args.matmul_precision:
        before = jax.config.jax_default_matmul_precision
        jax.config.update("jax_default_matmul_precision", args.matmul_precision)
        jax.config.update("jax_default_matmul_precision", before)
    return []


def build(args, unroll):
    """Random-init hopper-shaped estimator and its stacked target params."""
    if args.tiny:
        config = DiffusionConfig(horizon=8, n_diffusion_steps=8, dim=8, dim_mults=(1, 2))
        n_policies, n_samples, T_gen, hidden = 2, 4, 15, (32, 32)
    else:
        config = DiffusionConfig(horizon=8, n_diffusion_steps=256, dim=32, dim_mults=(1, 2, 4, 8))
        n_policies, n_samples, T_gen, hidden = 10, 50, 768, (256, 256)
    n_policies = args.policies or n_policies
    n_samples = args.samples or n_samples
    T_gen = args.T_gen or T_gen
    key = jax.random.PRNGKey(0)
    k_model, k_data, k_reward, k_beh, k_tgt = jax.random.split(key, 5)
    model = make_model(config, S + A)
    params = model.init(k_model, jnp.zeros((1, config.horizon, S + A)), jnp.zeros((1,), jnp.int32))
    # near-identity normaliser; states centred on a healthy hopper pose (height 1.25, upright)
    mean = jnp.zeros(S + A).at[0].set(1.25)
    std = jnp.ones(S + A).at[:2].set(0.1)
    diffusion = TrainedDiffusion(config=config, obs_dim=S, act_dim=A, params=params,
                                 schedule=cosine_schedule(config.n_diffusion_steps),
                                 normalizer=Normalizer(mean=mean, std=std))
    rng = np.random.default_rng(0)
    obs = (np.asarray(mean[:S]) + 0.02 * rng.standard_normal((2000, S))).astype(np.float32)
    act = rng.uniform(-1, 1, (2000, A)).astype(np.float32)
    rewards = (obs[:, 5] + 1.0 - 1e-3 * (act**2).sum(1)).astype(np.float32)
    data = Transitions(obs, act, rewards, obs, np.zeros(2000, bool), np.zeros(2000, bool))
    reward = RewardModel.fit(data, k_reward, n_members=5, max_epochs=2)
    policy = GaussianPolicy(S, A, hidden=hidden)
    est = StitchOPE(diffusion, reward, policy, behavior=(policy, policy.init(k_beh)), guidance=GuidanceConfig.d4rl(),
                    T_gen=T_gen, n_samples=n_samples, gamma=0.99, score_mode=args.score_mode,
                    init_states=obs[:100], is_terminal=hopper_is_terminal, unroll=unroll,
                    sampler=SamplerConfig(method=args.sampler, steps=args.sampler_steps, eta=args.eta,
                                          matmul_dtype=args.matmul_dtype))
    return est, policy.init_stack(k_tgt, n_policies), config


def markdown(rows):
    head = ("| sampler (steps) | unroll | trials | policies × samples | compile s | median run s | s per trial | "
            "runs s |\n|---|---|---|---|---|---|---|---|")
    lines = [f"| {r['sampler']} ({r['sampler_steps']}) | {r['unroll']} | {r['trials']} | "
             f"{r['policies']} × {r['samples']} | {r['compile_s']:.1f} | "
             f"{r['median_s']:.2f} | {r['median_s'] / r['trials']:.2f} | "
             f"{', '.join(f'{t:.2f}' for t in r['runs_s'])} |" for r in rows]
    return "\n".join([head] + lines)


def main(argv=None):
    args = parse_args(argv)
    if args.matmul_precision:
        jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    device = devices.describe()
    meta = dict(device=device["device"], platform=device["backend"], jax=jax.__version__,
                xla_flags=os.environ.get("XLA_FLAGS", ""), argv=sys.argv[1:], date=time.strftime("%Y-%m-%d"),
                score_mode=args.score_mode, matmul_precision=args.matmul_precision, sampler=args.sampler,
                sampler_steps=args.sampler_steps, eta=args.eta, matmul_dtype=args.matmul_dtype)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    rows = []
    for unroll in (int(u) for u in args.unroll.split(",")):
        est, targets, config = build(args, unroll)
        chunks = num_chunks(est.T_gen, config.horizon)
        for trials in (int(k) for k in args.trials.split(",")):
            compile_s = est.compile(targets, trials=trials)
            runs, values = [], None
            for rep in range(args.repeats):
                started = time.perf_counter()
                values = est.estimate(targets, jax.random.PRNGKey(rep), trials=trials)
                runs.append(time.perf_counter() - started)
            profile_dir = None
            if args.profile:
                profile_dir = os.path.join(args.profile, f"unroll{unroll}_trials{trials}")
                with jax.profiler.trace(profile_dir):
                    est.estimate(targets, jax.random.PRNGKey(args.repeats), trials=trials)
            n_policies = int(jax.tree_util.tree_leaves(targets)[0].shape[0])
            sampler_steps = est.sampler.n_steps(config.n_diffusion_steps)
            rows.append(dict(unroll=unroll, trials=trials, policies=n_policies, samples=est.n_samples,
                             T_gen=est.T_gen, horizon=config.horizon, n_diffusion_steps=config.n_diffusion_steps,
                             sampler=args.sampler, sampler_steps=sampler_steps,
                             dim=config.dim, dim_mults=list(config.dim_mults), chunks=chunks,
                             sequential_unet_calls=chunks * sampler_steps,
                             windows_per_call=trials * n_policies * est.n_samples, compile_s=compile_s,
                             runs_s=runs, median_s=statistics.median(runs),
                             values_finite=bool(np.isfinite(values).all()), profile_dir=profile_dir))
            with open(args.out, "w") as f:
                json.dump(dict(meta=meta, results=rows), f, indent=2)
            print(f"unroll {unroll}, {trials} trial(s): compile {compile_s:.1f} s, median {rows[-1]['median_s']:.2f} s",
                  flush=True)
    print(f"\n{meta['device']} ({meta['platform']}), jax {meta['jax']}, score mode {args.score_mode}, sampler "
          f"{args.sampler} ({rows[-1]['sampler_steps']} steps), matmuls {args.matmul_dtype}\n")
    print(markdown(rows))


if __name__ == "__main__":
    main()
