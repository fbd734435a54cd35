"""Training throughput of the trajectory diffusion model (steps/s of `stitch_jax.diffusion.train.train_block`).

Hopper config by default (denoisers/hopper.json: S = 11, A = 3, T = 8, D = 256, the reference 3.96 M
parameter U-Net) on synthetic transitions (their content does not change the speed). For every variant (conv
implementation x scan unroll x batch size): compile time (AOT lower + compile, separate), one warm-up block, then
`--repeats` timed blocks of `--block` steps; steps/s is the median over the timed blocks. Prints a markdown table
and writes JSON to --out (rewritten after every variant, so a timeout keeps what finished).

    PYTHONPATH=.:/tmp/site python3 experiments/bench/bench_train.py --out $OUT/train.json
    JAX_PLATFORMS=cpu PYTHONPATH=. python3 experiments/bench/bench_train.py --tiny --out /tmp/train_tiny.json
"""

import argparse
import itertools
import json
import pathlib
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax import devices, paths
from stitch_jax.data.transitions import Transitions
from stitch_jax.data.normalize import Normalizer
from stitch_jax.data.windows import window_starts
from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.train import init_train_state, train_block

HOPPER_CONFIG = paths.DENOISER_CONFIGS / "hopper.json"


def base_config(tiny: bool) -> tuple[DiffusionConfig, int, int, int]:
    """(config, obs_dim, act_dim, n_transitions): denoisers/hopper.json with hopper's S = 11, A = 3."""
    if tiny:
        return DiffusionConfig(horizon=4, n_diffusion_steps=16, dim=8, dim_mults=(1, 2)), 3, 1, 2000
    raw = json.loads(HOPPER_CONFIG.read_text())
    raw.pop("task", None)
    return DiffusionConfig.from_dict(raw), 11, 3, 200_000


def synthetic_transitions(n: int, obs_dim: int, act_dim: int, episode: int = 1000) -> Transitions:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    timeouts = (np.arange(n) % episode) == episode - 1
    return Transitions(obs, np.tanh(rng.normal(size=(n, act_dim))), rng.normal(size=n), obs, np.zeros(n, bool),
                       timeouts)


def bench_variant(config: DiffusionConfig, data, obs_dim: int, act_dim: int, block: int, repeats: int) -> dict:
    t0 = time.perf_counter()
    state = jax.block_until_ready(init_train_state(config, obs_dim, act_dim, jax.random.PRNGKey(0)))
    init_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = train_block.lower(state, *data, config=config, obs_dim=obs_dim, n_steps=block).compile()
    compile_s = time.perf_counter() - t0
    state, losses = compiled(state, *data)  # warm-up
    jax.block_until_ready(losses)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, losses = compiled(state, *data)
        jax.block_until_ready(losses)
        rates.append(block / (time.perf_counter() - t0))
    final_loss = float(np.mean(np.asarray(losses)))
    if not np.isfinite(final_loss):
        raise FloatingPointError(f"non-finite training loss {final_loss} in variant {config}")
    return {"conv": config.conv, "scan_unroll": config.scan_unroll, "batch_size": config.batch_size,
            "init_compile_s": init_s, "compile_s": compile_s, "steps_per_s": statistics.median(rates),
            "steps_per_s_min": min(rates), "steps_per_s_max": max(rates), "timed_blocks": repeats,
            "block_steps": block, "final_block_loss": final_loss}


def markdown(rows: list[dict]) -> str:
    lines = ["| conv | unroll | batch | compile s | steps/s (median) | min | max | ms/step |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['conv']} | {r['scan_unroll']} | {r['batch_size']} | {r['compile_s']:.1f} | "
                     f"{r['steps_per_s']:.1f} | {r['steps_per_s_min']:.1f} | {r['steps_per_s_max']:.1f} | "
                     f"{1000 / r['steps_per_s']:.3f} |")
    return "\n".join(lines)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="JSON output path")
    parser.add_argument("--tiny", action="store_true", help="tiny model and data: a CPU smoke run")
    parser.add_argument("--batch", type=int, nargs="+", default=None, help="batch sizes (default 128 1024)")
    parser.add_argument("--conv", nargs="+", default=["einsum", "lax"], choices=["einsum", "lax"])
    parser.add_argument("--unroll", type=int, nargs="+", default=[1], help="lax.scan unroll factors")
    parser.add_argument("--block", type=int, default=None, help="steps per timed block (default 1000; tiny 20)")
    parser.add_argument("--repeats", type=int, default=5, help="timed blocks per variant (median reported)")
    args = parser.parse_args(argv)
    if args.repeats < 3:
        parser.error("--repeats must be >= 3")
    return args


def check(argv=None) -> list:
    """`argv` parsed and validated as `main` does, without running anything (no eval configs: returns [])."""
    parse_args(argv)
    return []


def main(argv=None) -> dict:
    args = parse_args(argv)
    base, obs_dim, act_dim, n = base_config(args.tiny)
    batches = args.batch or ([16, 64] if args.tiny else [128, 1024])
    block = args.block or (20 if args.tiny else 1000)
    transitions = synthetic_transitions(n, obs_dim, act_dim)
    data = jax.device_put((transitions, jnp.asarray(window_starts(transitions, base.horizon)),
                           Normalizer.for_transitions(transitions)))
    device = devices.describe()
    result = {"benchmark": "diffusion training throughput", "device": device["device"],
              "platform": device["backend"], "jax": jax.__version__, "python": platform.python_version(),
              "model": {"horizon": base.horizon, "n_diffusion_steps": base.n_diffusion_steps, "dim": base.dim,
                        "dim_mults": list(base.dim_mults), "obs_dim": obs_dim, "act_dim": act_dim},
              "n_transitions": n, "rows": []}
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"device: {device['device']} ({device['backend']}), jax {jax.__version__}")
    for conv, unroll, batch in itertools.product(args.conv, args.unroll, batches):
        config = base.replace(conv=conv, scan_unroll=unroll, batch_size=batch, block_steps=block)
        row = bench_variant(config, data, obs_dim, act_dim, block, args.repeats)
        result["rows"].append(row)
        print(f"conv={conv} unroll={unroll} batch={batch}: {row['steps_per_s']:.1f} steps/s "
              f"(compile {row['compile_s']:.1f} s)", flush=True)
        out.write_text(json.dumps(result, indent=2))
    print()
    print(markdown(result["rows"]))
    return result


if __name__ == "__main__":
    main()
