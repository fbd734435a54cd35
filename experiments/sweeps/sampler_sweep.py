"""STITCH-OPE metrics and seconds against the reverse-process sampler: DDPM over all D steps vs DDIM with fewer.

One denoiser (the eval config's `fit.stitch`, trained or loaded once as the runner does) and the runner's keys
(`runner.estimator_key(seed, "stitch", ...)`), so a sampler's estimates equal those of `python -m stitch_jax
evaluate ... --set 'fit.stitch.sampler={...}'`. Per sampler: compile seconds, the metrics of the first warm
`estimate` (`estimators.base.evaluate`) and the median seconds of it and `--repeats` more warm runs (their
process CPU seconds too: a steadier measure than wall time on a shared CPU); the device.

    JAX_PLATFORMS=cpu .venv/bin/python experiments/sweeps/sampler_sweep.py --task pendulum --set seed=1 \\
        --samplers ddpm,ddim:16,ddim:8,ddim:4 --out runs/sampler_sweep/pendulum
    python3 experiments/sweeps/sampler_sweep.py --task hopper --samplers ddpm,ddim:64,ddim:32,ddim:16 --out $OUT/sweep

`--samplers`: comma-separated `ddpm`, `ddim:K` or `ddim:K:eta`: each sets the sampler's method, steps and eta; its
other fields (e.g. `clip_denoised`) are the config's `fit.stitch.sampler`. The estimator (denoiser, reward model,
x̂₀ bounds) is fitted once and shared by every sampler. The same `--task/--config/--trials/--set`
arguments as `evaluate` (`--set fit.stitch.diffusion=<trained run dir>` skips training). Writes
<out>/sampler_sweep.json after every sampler and prints a markdown table.
"""

import argparse
import json
import pathlib
import statistics
import sys
import time

import jax

from stitch_jax import cli, runner
from stitch_jax.diffusion.sampler import SamplerConfig
from stitch_jax.estimators.base import evaluate
from stitch_jax.suites.load import load_suite


def parse_sampler(text: str) -> dict:
    """`ddpm`, `ddim:K` or `ddim:K:eta` -> the SamplerConfig fields it sets (method, steps, eta)."""
    parts = text.strip().split(":")
    if parts[0] == "ddpm" and len(parts) == 1:
        return dict(method="ddpm", steps=None, eta=0.0)
    if parts[0] == "ddim" and len(parts) in (2, 3):
        return dict(method="ddim", steps=int(parts[1]), eta=float(parts[2]) if len(parts) == 3 else 0.0)
    raise argparse.ArgumentTypeError(f"--samplers entries are ddpm, ddim:K or ddim:K:eta, got {text!r}")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    cli.add_evaluate_arguments(p)
    p.add_argument("--samplers", default="ddpm,ddim:16,ddim:8", help="comma-separated ddpm | ddim:K | ddim:K:eta")
    p.add_argument("--repeats", type=int, default=3, help="timed warm runs per sampler after the scored one")
    return p.parse_args(argv)


def markdown(rows) -> str:
    head = ("| sampler | denoiser calls / chunk | Log-RMSE | Spearman | Regret@1 | compile s | median estimate s | "
            "s per trial |\n|---|---|---|---|---|---|---|---|")
    fmt = lambda m: f"{m['mean']:.3f} ± {m['se']:.3f}"  # noqa: E731
    lines = [f"| {r['label']} | {r['steps']} | {fmt(r['metrics']['log_rmse'])} | {fmt(r['metrics']['spearman'])} | "
             f"{fmt(r['metrics']['regret_at_1'])} | {r['compile_s']:.1f} | {r['median_s']:.2f} | "
             f"{r['median_s'] / r['trials']:.2f} |" for r in rows]
    return "\n".join([head] + lines)


def check(argv=None) -> list:
    """`argv` parsed and validated as `main` does, without running anything: the eval config once per sampler, its
    `fit.stitch.sampler` set to that sampler's fields over the config's."""
    args = parse_args(argv)
    config = cli.eval_config_from_args(args)
    stitch = config.fit.get("stitch", {})
    return [config.replace(fit={**config.fit, "stitch": {**stitch, "sampler": {**stitch.get("sampler", {}),
                                                                              **parse_sampler(text)}}})
            for text in args.samplers.split(",")]


def main(argv=None):
    args = parse_args(argv)
    samplers = [(text.strip(), parse_sampler(text)) for text in args.samplers.split(",")]
    config = cli.eval_config_from_args(args)
    out = pathlib.Path(args.out or f"runs/sampler_sweep/{args.task}")
    out.mkdir(parents=True, exist_ok=True)
    suite = load_suite(config.task, config.suite_root)
    data = runner.config_dataset(suite, config)
    seed, trials = config.seed, config.trials
    fitted, info = runner.build_estimator("stitch", config, suite, data, out / "stitch", progress=not args.no_progress)
    meta = dict(device=runner.device(), versions=runner.versions(), argv=sys.argv[1:], config=config.to_dict(),
                denoiser=info.get("denoiser"), date=time.strftime("%Y-%m-%d"))
    rows = []
    for label, fields in samplers:
        sampler = fitted.sampler.replace(**fields)
        sampler.n_steps(fitted.diffusion.config.n_diffusion_steps)
        est = fitted.replace(sampler=sampler)
        key = runner.estimator_key(seed, "stitch", "estimate")
        result = evaluate(est, suite, key, trials, top_k=config.top_k)
        runs, cpu = [], []
        for _ in range(args.repeats):
            started, cpu_started = time.perf_counter(), time.process_time()
            est.estimate(suite.target_params, key, trials=trials)
            runs.append(time.perf_counter() - started)
            cpu.append(time.process_time() - cpu_started)
        rows.append(dict(label=label, sampler=sampler.to_dict(), steps=sampler.n_steps(est.diffusion.config
                                                                                        .n_diffusion_steps),
                         trials=trials, metrics=result["metrics"], estimates=result["estimates"],
                         compile_s=result["compile_s"], scored_run_s=result["estimate_s"], runs_s=runs, cpu_s=cpu,
                         median_s=statistics.median(runs + [result["estimate_s"]])))
        (out / "sampler_sweep.json").write_text(json.dumps(dict(meta=meta, oracle=result["oracle"], results=rows),
                                                           indent=1))
        print(f"{label}: {markdown(rows[-1:]).splitlines()[-1]}", flush=True)
    print(f"\n{meta['device']['device']} ({meta['device']['backend']}), {config.task}, {trials} trials\n")
    print(markdown(rows))


if __name__ == "__main__":
    main()
