"""Toy 2-D figures of spec §8: windowed stitching vs full-trajectory diffusion, and negative guidance.

`write_toy_figures(out_dir)` writes `toy_stitching.png` and `toy_negative_guidance.png` into `out_dir` and logs
the measured effects (`python -m stitch_jax toy-figures`, `make toy-figures`: into experiments/results; `--tiny`
is a fast smoke run).

1. Stitching. Data: up-right rollouts from (0, 0) and down-right rollouts from (0, 4.5), an "X". Target: up-right
   until x = 2, then down-right (a "^", never seen whole in the data). A full-trajectory model (T = 128, one
   window conditioned on the start) is compared with a windowed model (T = 8, stitched: each window conditioned
   on the previous window's last state). Guidance is target-only with the reference's toy settings (action_scale
   0.2, adaptive, k_guide 2, unit-norm rows; in 1-D that is 0.2·sign(∇ₐ log π)).
2. Negative guidance. Data: N(π/100, 0.2²) headings from (0, 0); target N(−π/100, 0.2²). A full-trajectory model
   (T = 128, as in the reference) is sampled with target guidance alone and with target minus behavior guidance,
   same action_scale; the right panel repeats both at other multiples of that scale. Scores are
   the true Gaussian scores of the logged angle (policy std and the environment's heading noise combined),
   without row normalisation: in 1-D, unit-norm rows turn both scores into signs, which is no longer the
   p_β·π/β argument the method rests on. action_scale = (dataset action std)², so that the raw-unit step
   action_scale·∇ₐ log π is the score step of the normalised model. The reference's settings (action_scale 4,
   unit-norm rows) are run as well and reported in the printout.

The action column of the diffusion models is the heading angle in raw radians.
"""

import functools
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.sampler import sample_chunk
from stitch_jax.diffusion.stitching import stitch
from stitch_jax.diffusion.train import train_diffusion
from stitch_jax.envs import toy
from stitch_jax.figures import _pyplot
from stitch_jax.policies.scores import score

T_GEN = toy.EPISODE_LENGTH

SIZES = {
    "default": dict(n_rollouts=500, full_steps=1200, window_steps=2500, samples=64, overlap_samples=256),
    "tiny": dict(n_rollouts=40, full_steps=30, window_steps=60, samples=8, overlap_samples=8),
}

SWEEP = (0.25, 0.5, 1.0, 2.0, 4.0)
"""Multiples of the overlap action_scale at which the right panel of toy_negative_guidance.png samples again."""

STITCH_GUIDANCE = GuidanceConfig(action_scale=0.2, ratio=1.0, use_neg_grad=False, normalize_grad=True, clamp=False,
                                 k_guide=2, adaptive=True)


def model_config(horizon: int, steps: int, full_batch: int = 16) -> DiffusionConfig:
    """Small CPU-sized models: x0-prediction, D = 32, dim 16, 3 U-Net levels (the full model's receptive field
    still spans all 128 rows). x0-prediction is used because with D = 32 the cosine schedule's last beta is
    0.999, where an epsilon model's first reverse steps amplify its errors ~30x. Training runs in equal blocks
    (one compilation)."""
    full = horizon >= 64
    block = next(b for b in range(min(250, steps), 0, -1) if steps % b == 0)
    return DiffusionConfig(horizon=horizon, n_diffusion_steps=32, predict_epsilon=False, dim=16, dim_mults=(1, 2, 4),
                           learning_rate=1e-3, lr_schedule="cosine", batch_size=full_batch if full else 64,
                           steps=steps, ema_decay=0.99, block_steps=block, checkpoint_every=0)


def overlap_guidance(action_var: float, use_neg_grad: bool, reference: bool = False) -> GuidanceConfig:
    """Guidance of the overlap task (see the module doc); `reference` gives the reference's toy settings."""
    if reference:
        return GuidanceConfig(action_scale=4.0, ratio=1.0, use_neg_grad=use_neg_grad, normalize_grad=True,
                              clamp=False, k_guide=2, adaptive=True)
    return GuidanceConfig(action_scale=action_var, ratio=1.0, use_neg_grad=use_neg_grad, normalize_grad=False,
                          clamp=False, k_guide=2, adaptive=True)


@functools.partial(jax.jit, static_argnames=("n", "target", "behavior"))
def generate(diffusion, key, target_params, behavior_params, guidance, *, n, target, behavior):
    """n trajectories of T_GEN rows from (0, 0): `(states [n, T_GEN, 2], angles [n, T_GEN])`.

    A model with horizon >= T_GEN is sampled as one window conditioned on the start (its first T_GEN rows); a
    shorter one is stitched window after window.
    """
    def target_score(obs, act):
        return score(target, target_params, obs, act)

    def negative_score(obs, act):
        return score(behavior, behavior_params, obs, act)

    behavior_score = None if behavior is None else negative_score

    starts = jnp.zeros((n, toy.OBS_DIM), jnp.float32)
    if diffusion.config.horizon >= T_GEN:
        rows = sample_chunk(diffusion, starts, key, target_score, behavior_score, guidance)[:, :T_GEN]
        return rows[..., :toy.OBS_DIM], rows[..., toy.OBS_DIM]
    out = stitch(diffusion, starts, key, T_GEN, target_score, behavior_score, guidance)
    return out.states, out.actions[..., 0]


def endpoint_distance(states, expected):
    """Mean Euclidean distance of the paths' last states `states [n, L, 2]` to `expected [L, 2]`'s last state."""
    return float(np.linalg.norm(np.asarray(states)[:, -1] - np.asarray(expected)[-1], axis=-1).mean())


def path_distance(states, expected):
    """Mean over paths and rows of the distance to the expected path row by row: `[n, L, 2]`, `[L, 2]`."""
    return float(np.linalg.norm(np.asarray(states) - np.asarray(expected)[None], axis=-1).mean())


def run_stitching(key, n_rollouts, full_steps, window_steps, samples, progress=True, full_batch=16):
    """Train both models on the stitching data and sample them under the switching target -> dict."""
    k_data, k_full, k_win, k_sample = jax.random.split(key, 4)
    data = toy.stitching_dataset(k_data, n_rollouts)
    target, target_params = toy.stitching_target()
    target_params = toy.logged_action_params(target_params)
    expected = toy.expected_path(target, target_params, jnp.zeros(2), T_GEN - 1)
    out = {"data": data.episodes().observations, "expected": np.asarray(expected)}
    for name, horizon, steps, k in (("full", T_GEN, full_steps, k_full), ("windowed", 8, window_steps, k_win)):
        model = train_diffusion(model_config(horizon, steps, full_batch), data, k, progress=progress)
        states, _ = generate(model, k_sample, target_params, None, STITCH_GUIDANCE, n=samples, target=target,
                             behavior=None)
        out[name] = np.asarray(states)
        out[name + "_model"] = model
    return out


def run_overlap(key, n_rollouts, full_steps, samples, progress=True, full_batch=16, *, extras=True,
                sweep=()):
    """Train a full model on the overlap data and sample it with and without negative guidance -> dict.

    `extras` adds unguided samples and the reference's settings; `sweep` lists multiples of the action_scale at
    which both variants are sampled again (action_scale is traced: no recompilation).
    """
    k_data, k_model, k_sample = jax.random.split(key, 3)
    data = toy.overlap_dataset(k_data, 2 * n_rollouts)
    target, target_params = toy.overlap_target()
    behavior, behavior_params = toy.overlap_behavior()
    target_params = toy.logged_action_params(target_params)
    behavior_params = toy.logged_action_params(behavior_params)
    model = train_diffusion(model_config(T_GEN, full_steps, full_batch), data, k_model, progress=progress)
    action_var = float(model.normalizer.std[toy.OBS_DIM]) ** 2
    runs = {"no_neg": overlap_guidance(action_var, False), "neg": overlap_guidance(action_var, True)}
    if extras:
        runs["unguided"] = GuidanceConfig.unguided()
        runs["reference no_neg"] = overlap_guidance(action_var, False, reference=True)
        runs["reference neg"] = overlap_guidance(action_var, True, reference=True)

    def sample(guidance):
        states, angles = generate(model, k_sample, target_params, behavior_params, guidance, n=samples,
                                  target=target, behavior=behavior)
        return np.asarray(states), np.asarray(angles)

    out = {"data": data.episodes().observations, "action_var": action_var, "model": model, "sweep": {}}
    for name, guidance in runs.items():
        out[name] = sample(guidance)
    for mult in sweep:
        out["sweep"][mult] = {name: np.asarray(toy.heading(sample(runs[name].replace(
            action_scale=mult * action_var))[0])) for name in ("no_neg", "neg")}
    return out


def plot_stitching(res, path):
    plt = _pyplot()
    expected = res["expected"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 5), sharex=True, sharey=True)
    panels = (("Training data (two behaviors)", res["data"][:: max(1, len(res["data"]) // 60)], "tab:gray", False),
              ("Full-trajectory diffusion (T = 128)", res["full"], "tab:red", True),
              ("Windowed stitching (T = 8, stitched)", res["windowed"], "tab:blue", True))
    for ax, (title, paths, color, generated) in zip(axes, panels):
        for p in paths:
            ax.plot(p[:, 0], p[:, 1], color=color, lw=0.7, alpha=0.5)
        ax.plot(expected[:, 0], expected[:, 1], "k--", lw=2, label="target's expected path")
        ax.plot([0], [0], "ko", ms=6, label="start (0, 0)")
        ax.axvline(toy.STITCH_THRESHOLD, color="k", lw=0.5, ls=":")
        if generated:
            distance = endpoint_distance(paths, expected)
            title += f"\n{len(paths)} samples; mean endpoint distance\nto the target's endpoint: {distance:.2f}"
        ax.set_title(title)
        ax.set_xlabel("x")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y")
    axes[0].legend(loc="upper left", fontsize=9)
    fig.suptitle("Stitching: the target goes up-right until x = 2, then down-right (target-guided samples from (0, 0))")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_overlap(res, path, n_drawn=64):
    plt = _pyplot()
    length = toy.K * (T_GEN - 1)
    fig, axes = plt.subplots(1, 3, figsize=(17, 5), gridspec_kw={"width_ratios": [1, 1, 0.85]})
    panels = (("Target guidance only", "no_neg", "tab:orange"),
              ("Target guidance − behavior guidance (negative)", "neg", "tab:green"))
    headlines = ((toy.OVERLAP_TARGET_MU, "tab:blue", "target heading −π/100"),
                 (toy.OVERLAP_BEHAVIOR_MU, "tab:red", "behavior heading +π/100"))
    for ax, (title, name, color) in zip(axes[:2], panels):
        for p in res["unguided"][0][:n_drawn]:
            ax.plot(p[:, 0], p[:, 1], color="tab:gray", lw=0.5, alpha=0.2)
        for p in res[name][0][:n_drawn]:
            ax.plot(p[:, 0], p[:, 1], color=color, lw=0.6, alpha=0.5)
        for mu, c, label in headlines:
            ax.plot([0, length * np.cos(mu)], [0, length * np.sin(mu)], color=c, lw=2.5, label=label)
        ax.plot([], [], color="tab:gray", label=f"unguided samples ({n_drawn} drawn)")
        ax.plot([], [], color=color, label=f"guided samples ({n_drawn} drawn)")
        heading = np.asarray(toy.heading(res[name][0]))
        ax.set_title(f"{title}\nmean heading over {len(heading)}: {heading.mean():+.4f} rad "
                     f"(target {toy.OVERLAP_TARGET_MU:+.4f})")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_ylim(-0.5, 0.5)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    ax = axes[2]
    mults = sorted(res["sweep"])
    for name, color, label in (("no_neg", "tab:orange", "target only"), ("neg", "tab:green", "with negative")):
        h = [res["sweep"][m][name] for m in mults]
        ax.errorbar(mults, [x.mean() for x in h], yerr=[x.std() / np.sqrt(len(x)) for x in h], color=color,
                    marker="o", capsize=3, label=label)
    for mu, c, label in headlines:
        ax.axhline(mu, color=c, lw=2, label=label)
    ax.axvline(1.0, color="k", lw=0.8, ls=":", label="scale of the left panels")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("action_scale / (dataset action std)²")
    ax.set_ylabel("mean heading (rad)")
    ax.set_title("Mean heading vs guidance scale (± s.e.)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle("Negative guidance on the overlap task: behavior N(π/100, 0.2²), target N(−π/100, 0.2²), "
                 f"full-trajectory model; same action_scale = {res['action_var']:.3f} in both left panels")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_toy_figures(out_dir, *, seed: int = 0, tiny: bool = False, progress: bool = True, log=print) -> tuple:
    """Train and sample both toy experiments (`SIZES["tiny"]` when `tiny`) from `PRNGKey(seed)`, write
    `out_dir/toy_stitching.png` and `out_dir/toy_negative_guidance.png`, and log the measured effects; returns the
    two paths."""
    sizes = SIZES["tiny" if tiny else "default"]
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    k_stitch, k_overlap = jax.random.split(jax.random.PRNGKey(seed))

    start = time.perf_counter()
    st = run_stitching(k_stitch, sizes["n_rollouts"], sizes["full_steps"], sizes["window_steps"], sizes["samples"],
                       progress)
    stitching_png, overlap_png = out_dir / "toy_stitching.png", out_dir / "toy_negative_guidance.png"
    plot_stitching(st, stitching_png)
    log(f"stitching: mean endpoint distance to the target's expected endpoint {st['expected'][-1].round(2)}: "
        f"full {endpoint_distance(st['full'], st['expected']):.3f}, "
        f"windowed {endpoint_distance(st['windowed'], st['expected']):.3f}; mean path distance: "
        f"full {path_distance(st['full'], st['expected']):.3f}, "
        f"windowed {path_distance(st['windowed'], st['expected']):.3f}")

    ov = run_overlap(k_overlap, sizes["n_rollouts"], sizes["full_steps"], sizes["overlap_samples"], progress,
                     sweep=SWEEP)
    plot_overlap(ov, overlap_png)
    log(f"overlap (target heading {toy.OVERLAP_TARGET_MU:+.4f}, behavior {toy.OVERLAP_BEHAVIOR_MU:+.4f}, "
        f"action_scale {ov['action_var']:.4f}):")
    for name in ("unguided", "no_neg", "neg", "reference no_neg", "reference neg"):
        states, angles = ov[name]
        h = np.asarray(toy.heading(states))
        log(f"  {name:17s} mean heading {h.mean():+.4f} (s.e. {h.std() / np.sqrt(len(h)):.4f}), "
            f"|heading - target| {abs(h.mean() - toy.OVERLAP_TARGET_MU):.4f}, mean angle {angles.mean():+.4f} "
            f"(std {angles.std():.3f})")
    for mult, runs in ov["sweep"].items():
        log(f"  action_scale x{mult:<5g} mean heading: target only {runs['no_neg'].mean():+.4f}, "
            f"with negative {runs['neg'].mean():+.4f}")
    log(f"wrote {stitching_png} and {overlap_png} in {time.perf_counter() - start:.0f} s")
    return stitching_png, overlap_png
