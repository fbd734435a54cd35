"""Time the shared oracle: `rollout_returns` for P policies x n rollouts x H steps (default hopper 10 x 200 x 768).

    PYTHONPATH=.:/tmp/site python3 experiments/bench/bench_oracle.py --out $OUT/bench_oracle.json
    JAX_PLATFORMS=cpu .venv/bin/python experiments/bench/bench_oracle.py --tiny --out /tmp/bench_oracle.json

The first call compiles and runs; then `--repeats` calls with fresh keys run the cached program. Compile time
is estimated as first call minus the median run. Policies are randomly initialised tanh-Gaussian MLPs; the cost
does not depend on their quality, since every rollout runs all H steps (fixed shapes, masked after a fall).
Prints a markdown table and writes the numbers as JSON to --out.
"""

import argparse
import json
import pathlib
import statistics
import time

import jax
import numpy as np

from stitch_jax import devices
from stitch_jax.envs import make_task, rollout_returns
from stitch_jax.policies import GaussianPolicy


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, help="path of the JSON result")
    parser.add_argument("--task", default="hopper")
    parser.add_argument("--policies", type=int, default=10)
    parser.add_argument("--rollouts", type=int, default=200)
    parser.add_argument("--horizon", type=int, default=768)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tiny", action="store_true", help="CPU smoke test: 2 policies x 2 rollouts x 16 steps")
    args = parser.parse_args(argv)
    if args.tiny:
        args.policies, args.rollouts, args.horizon = 2, 2, 16
    if args.repeats < 3:
        parser.error(f"--repeats must be >= 3 (median of at least 3 runs), got {args.repeats}")
    return args


def check(argv=None) -> list:
    """`argv` parsed and validated as `main` does, without running anything (no eval configs: returns [])."""
    from stitch_jax.envs.registry import TASKS

    args = parse_args(argv)
    if args.task not in TASKS:
        raise ValueError(f"--task {args.task!r} is not a task; known: {', '.join(TASKS)}")
    return []


def timed(fn):
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - start, out


def main(argv=None):
    args = parse_args(argv)
    task = make_task(args.task)
    policy = GaussianPolicy(task.obs_dim, task.act_dim, hidden=tuple(args.hidden))
    key = jax.random.PRNGKey(args.seed)
    params = policy.init_stack(jax.random.fold_in(key, 0), args.policies)

    def call(i):
        return lambda: rollout_returns(task, policy, params, jax.random.fold_in(key, i + 1), args.rollouts,
                                       horizon=args.horizon)

    first_s, returns = timed(call(0))
    runs = [timed(call(i + 1))[0] for i in range(args.repeats)]
    median = statistics.median(runs)
    steps = args.policies * args.rollouts * args.horizon
    device = devices.describe()
    result = {
        "task": args.task, "policies": args.policies, "rollouts": args.rollouts, "horizon": args.horizon,
        "gamma": task.gamma, "hidden": args.hidden, "env_steps": steps,
        "first_call_s": first_s, "compile_s_estimate": first_s - median, "run_s_median": median, "runs_s": runs,
        "env_steps_per_s": steps / median,
        "mean_return_per_policy": np.asarray(returns).mean(axis=1).tolist(),
        "device": device["device"], "backend": device["backend"],
        "jax_version": jax.__version__, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    print("| task | P x n x H | env steps | first call (s) | compile ≈ (s) | run, median of "
          f"{args.repeats} (s) | env-steps/s | device |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {args.task} | {args.policies} x {args.rollouts} x {args.horizon} | {steps:,} | {first_s:.2f} | "
          f"{first_s - median:.2f} | {median:.3f} | {steps / median:,.0f} | {result['device']} |")
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
