"""Time `rank`'s estimators on 10 and on 100 candidate policies at the CPU demo sizes (the pendulum suite's 100k
behavior transitions, horizon 200).

Each estimator is fitted once (its fit does not depend on the candidates), as `rank` does (behavior cloned once for
those that use it), then for P = 10 (the suite's targets) and P = 100 (each target with 10 small perturbations of
its params): the estimate program is compiled (timed apart), run once more as warm-up, then timed `--repeats` times;
the median is reported. Writes JSON (`--out`) and prints a Markdown table.

    python experiments/bench/bench_rank.py --estimators fqe,mbr,wpdis,pdis --repeats 3 --out runs/benchmarks/rank.json
"""

import argparse
import json
import os
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax import rank, runner
from stitch_jax.policies import fit_behavior_cloning
from stitch_jax.suites import load_suite


def candidates(suite, copies: int, scale: float = 0.01):
    """The suite's targets, each as `copies` policies: itself and copies − 1 perturbations (Gaussian noise of
    `scale` × the leaf's std on every parameter), stacked `[targets · copies, ...]`."""
    keys = iter(jax.random.split(jax.random.PRNGKey(0), len(jax.tree.leaves(suite.target_params))))

    def spread(leaf):
        noise = jax.random.normal(next(keys), (copies,) + leaf.shape) * scale * jnp.std(leaf)
        noise = noise.at[0].set(0.0)
        return (leaf[None] + noise).swapaxes(0, 1).reshape((-1,) + leaf.shape[1:])

    return jax.tree.map(spread, suite.target_params)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--estimators", default="fqe,mbr,wpdis,pdis")
    parser.add_argument("--sizes", default="10,100", help="numbers of candidate policies (multiples of 10)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--trials", type=int, default=1)
    parser.add_argument("--fit", default="{}", help='JSON {estimator: fit keywords}, e.g. \'{"fqe": {"steps": 200}}\'')
    parser.add_argument("--out", default="runs/benchmarks/rank.json")
    args = parser.parse_args()
    suite = load_suite("pendulum")
    data = suite.dataset()
    sizes = [int(s) for s in args.sizes.split(",")]
    stacks = {P: candidates(suite, P // suite.n_targets) for P in sizes}
    horizon, gamma = suite.oracle["horizon"], suite.oracle["gamma"]
    behavior = None
    results = {"device": runner.device(), "versions": runner.versions(), "n_transitions": len(data),
               "horizon": horizon, "trials": args.trials, "repeats": args.repeats, "fit": json.loads(args.fit),
               "load_average": list(os.getloadavg()), "estimators": {}}
    for name in args.estimators.split(","):
        cls = runner.resolve_estimator(name)
        started = time.perf_counter()
        if name in rank.USES_BEHAVIOR and behavior is None:
            behavior = fit_behavior_cloning(data, jax.random.PRNGKey(1), progress=False)
            results["behavior_fit_s"] = time.perf_counter() - started
            started = time.perf_counter()
        settings = {**rank.FIT_DEFAULTS.get(name, {}), **json.loads(args.fit).get(name, {})}
        kwargs, _ = runner.fit_keywords(name, settings, data, 0, pathlib.Path("runs/bench_rank") / name, False)
        kwargs = {**runner.horizon_keywords(cls, {"horizon": horizon, "gamma": gamma}, kwargs), **kwargs}
        estimator = cls.fit(data, suite.policy, runner.estimator_key(0, name, "fit"), task=None,
                            behavior=behavior if name in rank.USES_BEHAVIOR else None, progress=False, **kwargs)
        record = {"fit_s": time.perf_counter() - started}
        for P, params in stacks.items():
            compile_s = estimator.compile(params, args.trials)
            key = runner.estimator_key(0, name, "estimate")
            jax.block_until_ready(estimator.estimate(params, key, trials=args.trials))  # warm-up
            times = []
            for _ in range(args.repeats):
                started = time.perf_counter()
                values = estimator.estimate(params, key, trials=args.trials)
                times.append(time.perf_counter() - started)
            assert values.shape == (args.trials, P) and np.all(np.isfinite(values))
            record[str(P)] = {"compile_s": compile_s, "estimate_s": times, "median_s": statistics.median(times)}
            print(f"{name} P={P}: compile {compile_s:.1f} s, estimate median {statistics.median(times):.2f} s "
                  f"({', '.join(f'{t:.2f}' for t in times)})", flush=True)
        record["load_average_after"] = list(os.getloadavg())
        results["estimators"][name] = record
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=1))
    head = "| estimator | fit s | " + " | ".join(f"P={P}: compile s, estimate s (median)" for P in sizes) + " |"
    print(head + "\n|" + "---|" * (2 + len(sizes)))
    for name, r in results["estimators"].items():
        cells = [f"{r[str(P)]['compile_s']:.1f}, {r[str(P)]['median_s']:.2f}" for P in sizes]
        print(f"| {name} | {r['fit_s']:.1f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
