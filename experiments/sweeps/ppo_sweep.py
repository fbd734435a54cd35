"""PPO hyper-parameter sweep on one MJX task, for choosing a suite recipe by measurement (GPU box).

Each named preset overrides the task's default suite PPO config; every run trains for at most `--seconds` wall
seconds (the learning-rate schedule spans the preset's `total_steps`) and records the training-return curve. An
optional env-throughput probe times bare vectorised env steps at several batch sizes. Writes one JSON (curves,
configs, steps/s, device) and prints a markdown table; each run is appended to the JSON as it finishes.

    PYTHONPATH=.:/tmp/site python3 experiments/sweeps/ppo_sweep.py --task hopper --seconds 100 --out $OUT/sweep.json \
        --presets g99 g997 g99_sgd
"""

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

from stitch_jax import devices  # noqa: E402
from stitch_jax.envs.registry import make_task  # noqa: E402
from stitch_jax.suites.recipe import default_recipe, stream_key  # noqa: E402
from stitch_jax.training.ppo import train_ppo  # noqa: E402

PRESETS = {
    "default": {},
    "g99": dict(gamma=0.99, unroll_length=32, total_steps=10_000_000),
    "g997": dict(gamma=0.997, unroll_length=20, num_epochs=8, num_minibatches=32, reward_scale=0.05,
                 ent_coef=1e-2, total_steps=10_000_000),
    "g99_sgd": dict(gamma=0.99, num_envs=1024, unroll_length=32, num_epochs=10, num_minibatches=16,
                    ent_coef=0.0, total_steps=8_000_000),
    "g995_big": dict(gamma=0.995, num_envs=8192, unroll_length=16, num_epochs=4, num_minibatches=16,
                     reward_scale=0.05, total_steps=40_000_000),
    "cheetah": dict(gamma=0.95, unroll_length=20, num_epochs=8, num_minibatches=32, reward_scale=1.0,
                    ent_coef=1e-3, total_steps=50_000_000),
}


def env_throughput(task, batches, steps=256) -> list:
    """Bare env steps/s of `task` with zero actions at each batch size (one jitted scan, warm median of 3)."""
    rows = []
    for n in batches:
        @jax.jit
        def run(key):
            s = jax.vmap(task.reset)(jax.random.split(key, n))

            def body(s, _):
                return jax.vmap(task.step)(s, jnp.zeros((n, task.act_dim))), None

            return jax.lax.scan(body, s, None, length=steps)[0].obs.sum()

        t0 = time.perf_counter()
        jax.block_until_ready(run(jax.random.PRNGKey(0)))
        compile_s = time.perf_counter() - t0
        times = []
        for i in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(run(jax.random.PRNGKey(i + 1)))
            times.append(time.perf_counter() - t0)
        rows.append({"batch": n, "compile_s": compile_s, "steps_per_s": n * steps / float(np.median(times))})
        print(f"env {task.name} batch {n}: {rows[-1]['steps_per_s']:,.0f} steps/s", flush=True)
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--presets", nargs="+", default=["default"], choices=sorted(PRESETS))
    parser.add_argument("--seconds", type=float, default=100.0)
    parser.add_argument("--snapshot-every", type=int, default=8)
    parser.add_argument("--probe", type=int, nargs="*", default=[], help="env batch sizes to time")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    task = make_task(args.task)
    base = default_recipe(args.task).ppo
    if base is None:
        parser.error(f"the suite recipe of {args.task} trains with SAC, not PPO: no PPO config to sweep from")
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"task": args.task, "device": devices.describe()["device"], "jax": jax.__version__,
              "seconds": args.seconds, "runs": []}
    if args.probe:
        result["env_throughput"] = env_throughput(task, args.probe)
    for name in args.presets:
        cfg = dataclasses.replace(base, **PRESETS[name])
        t0 = time.perf_counter()
        _, _, log = train_ppo(task, cfg, stream_key(0, "ppo"), snapshot_every=args.snapshot_every, progress=False,
                              max_seconds=args.seconds)
        wall = time.perf_counter() - t0
        ret = [None if not np.isfinite(r) else float(r) for r in log.mean_return]
        finite = [r for r in ret if r is not None]
        run = {"preset": name, "config": cfg.to_dict(), "wall_s": wall, "env_steps": int(log.env_steps[-1]),
               "steps_per_s": float(log.env_steps[-1] / max(log.wall_s[-1], 1e-9)), "best_return": max(finite),
               "final_return": finite[-1], "curve": {"env_steps": log.env_steps.tolist(), "return": ret,
                                                     "wall_s": log.wall_s.tolist()}}
        result["runs"].append(run)
        out.write_text(json.dumps(result, indent=2))
        print(f"| {name} | {run['env_steps']:,} | {run['steps_per_s']:,.0f} | {run['best_return']:.1f} | "
              f"{run['final_return']:.1f} | {wall:.0f} |", flush=True)
        print("   curve:", " ".join(f"{s / 1e6:.1f}M:{r:.0f}" for s, r in zip(log.env_steps, ret) if r is not None),
              flush=True)


if __name__ == "__main__":
    main()
