"""Build the MJX suites (hopper, walker2d, halfcheetah) on the GPU box, with timings.

For each task: `build_suite(default_recipe(task))` (PPO or SAC with snapshots, 32-rollout screening of every snapshot,
200-rollout oracle at horizon 768 for ~20 candidates, ladder + behavior selection, 1M-transition behavior dataset
for the normaliser stats), then the oracle benchmark of the issue: 10 targets × 200 rollouts × 768 steps, timed cold (compile + run)
and warm (run only). Writes OUT/<task>/ (the suite folder; copy it to stitch_jax/suites/data/<task>/) and
OUT/timings_<task>.json, and prints a markdown table. The suite is written before the benchmark runs.

    PYTHONPATH=.:/tmp/site python3 experiments/gpu_suite.py --task hopper --out $OUT
    PYTHONPATH=.:/tmp/site python3 experiments/gpu_suite.py --task hopper --bench-only --out stitch_jax/suites/data
    PYTHONPATH=.:/tmp/site python3 experiments/gpu_suite.py --task hopper --tiny --out /tmp/suite_tiny   # CPU check
"""

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import jax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from stitch_jax import devices  # noqa: E402
from stitch_jax.envs.registry import MJX_TASKS  # noqa: E402
from stitch_jax.suites.build import BuildInterrupted, build_suite  # noqa: E402
from stitch_jax.suites.load import load_suite  # noqa: E402
from stitch_jax.suites.recipe import default_recipe, stream_key  # noqa: E402


def tiny_recipe(task: str):
    """Sizes for a CPU end-to-end check only (seconds of env steps; the compiles dominate)."""
    recipe = default_recipe(task)
    if recipe.trainer == "ppo":
        training = dataclasses.replace(recipe.ppo, total_steps=4 * 8 * 4, num_envs=4, unroll_length=8,
                                       num_minibatches=2, num_epochs=1, hidden=(16, 16), value_hidden=(16, 16))
    else:
        training = dataclasses.replace(recipe.sac, total_steps=4 * 4, num_envs=4, gradient_steps=1, hidden=(16, 16),
                                       critic_hidden=(16, 16), batch_size=8, replay_size=16, warmup_steps=4)
    return dataclasses.replace(recipe, **{recipe.trainer: training}, snapshot_every=1, n_targets=3, screen_rollouts=2,
                               oracle_rollouts=3, dataset_transitions=64, eval_horizon=8, max_ppo_seconds=None)


def bench_oracle(suite, n_rollouts: int, horizon: int) -> dict:
    """Time `rollout_returns` on the suite's targets: first call (compile + run) and a second, warm call."""
    from stitch_jax.envs.rollout import rollout_returns

    out = {}
    for name, seed in (("cold_s", 11), ("warm_s", 12)):
        t0 = time.perf_counter()
        jax.block_until_ready(rollout_returns(suite.task, suite.policy, suite.target_params,
                                              jax.random.fold_in(stream_key(0, "oracle"), seed), n_rollouts,
                                              horizon=horizon, gamma=suite.task.gamma))
        out[name] = time.perf_counter() - t0
    steps = suite.n_targets * n_rollouts * horizon
    out.update(policies=suite.n_targets, rollouts=n_rollouts, horizon=horizon, env_steps=steps,
               warm_env_steps_per_s=steps / out["warm_s"])
    return out


def run_task(task: str, out_root: pathlib.Path, tiny: bool, bench: bool, ppo_seconds: float | None,
             deadline: float | None = None) -> dict:
    recipe = tiny_recipe(task) if tiny else default_recipe(task)
    if ppo_seconds is not None:
        recipe = dataclasses.replace(recipe, max_ppo_seconds=ppo_seconds if ppo_seconds > 0 else None)
    t0 = time.perf_counter()
    suite = build_suite(recipe, out_root, progress=True, resume=True, deadline=deadline,
                        work_dir=out_root / ".build" / task)
    total = time.perf_counter() - t0
    rec = suite.recipe
    t = rec["timings_s"]
    device = devices.describe()
    row = {"task": task, "device": device["device"], "backend": device["backend"],
           "trainer": recipe.trainer, "train_env_steps": rec["ladder"]["train_env_steps"],
           "train_updates": rec["ladder"]["train_updates"], "train_s": t[recipe.trainer],
           "train_env_steps_per_s": rec["ladder"]["train_env_steps"] / t[recipe.trainer],
           "final_train_return": rec["ladder"]["train_return"][-1], "screen_s": t["screen"],
           "oracle_candidates": len(rec["ladder"]["candidates"]), "oracle_s": t["oracle"], "dataset_s": t["dataset"], "build_s": total,
           "ladder_min": float(suite.oracle_values[0]), "ladder_max": float(suite.oracle_values[-1]),
           "behavior_value": suite.behavior_value, "oracle_values": suite.oracle_values.tolist(),
           "oracle_se": suite.oracle_se.tolist()}
    if bench:
        horizon = int(recipe.eval_horizon or suite.task.horizon)
        row["oracle_bench"] = bench_oracle(suite, recipe.oracle_rollouts, horizon)
    (out_root / f"timings_{task}.json").write_text(json.dumps(row, indent=2))
    return row


def table(rows) -> str:
    head = ("| task | device | trainer env steps | trainer s | trainer steps/s | final train return | screen s "
            "| oracle s (C candidates × n × H) | bench cold / warm s (10 × n × H) | dataset s | build s "
            "| ladder min → max | behavior |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        b = r.get("oracle_bench")
        bench = f"{b['cold_s']:.1f} / {b['warm_s']:.1f}" if b else "–"
        ret = r["final_train_return"]
        lines.append(f"| {r['task']} | {r['device']} | {r['trainer']} {r['train_env_steps']:,} | {r['train_s']:.1f} | "
                     f"{r['train_env_steps_per_s']:,.0f} | {'–' if ret is None else f'{ret:.1f}'} | "
                     f"{r['screen_s']:.1f} | {r['oracle_s']:.1f} (C = {r['oracle_candidates']}) | {bench} | "
                     f"{r['dataset_s']:.1f} | {r['build_s']:.1f} | "
                     f"{r['ladder_min']:.1f} → {r['ladder_max']:.1f} | {r['behavior_value']:.1f} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=MJX_TASKS, action="append",
                        help="task to build (repeatable; default: all three, in one process)")
    parser.add_argument("--out", required=True, help="root folder; writes OUT/<task>/ and OUT/timings_<task>.json")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes for a CPU end-to-end check")
    parser.add_argument("--no-bench", action="store_true", help="skip the 10 × 200 × 768 oracle benchmark")
    parser.add_argument("--bench-only", action="store_true",
                        help="only the oracle benchmark, on the suite already in OUT/<task>/ (JSON to stdout)")
    parser.add_argument("--ppo-seconds", type=float,
                        help="override the recipe's PPO wall-time cap (default none; <= 0: no cap)")
    parser.add_argument("--stop-after", type=float,
                        help="save and exit 75 after this many seconds; the next run resumes (OUT/.build/<task>)")
    args = parser.parse_args(argv)
    out_root = pathlib.Path(args.out)
    if args.bench_only:
        for task in args.task or MJX_TASKS:
            suite = load_suite(task, out_root)
            res = {"task": task, "device": devices.describe()["device"],
                   **bench_oracle(suite, suite.oracle["n"], suite.oracle["horizon"])}
            print(json.dumps(res, indent=2), flush=True)
        return []
    out_root.mkdir(parents=True, exist_ok=True)
    rows = []
    deadline = None if args.stop_after is None else time.perf_counter() + args.stop_after
    for task in args.task or MJX_TASKS:
        try:
            rows.append(run_task(task, out_root, args.tiny, not args.no_bench, args.ppo_seconds, deadline))
        except BuildInterrupted as err:
            print(err, flush=True)
            raise SystemExit(75) from None
        print(table(rows[-1:]), flush=True)
    print(table(rows))
    (out_root / "timings.md").write_text(table(rows) + "\n")
    return rows


if __name__ == "__main__":
    main()
