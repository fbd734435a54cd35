"""Evaluation figures (PNG, matplotlib Agg): estimate vs oracle scatter, generated beside real rollouts, values per
policy as bars with error bars."""

import pathlib
import warnings

import jax
import numpy as np

STATE_LABELS = {
    "pendulum": ("cos θ", "sin θ", "θ̇ (rad/s)"),
    "hopper": ("torso height z (m)", "torso angle (rad)", "thigh angle (rad)", "leg angle (rad)", "foot angle (rad)"),
    "walker2d": ("torso height z (m)", "torso angle (rad)", "right thigh angle (rad)", "right leg angle (rad)"),
    "halfcheetah": ("root z (m)", "root angle (rad)", "back thigh angle (rad)"),
}
"""Names (and units) of the first observation dimensions per task; others are labelled obs[d] (raw units)."""


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def state_label(task_name: str, dim: int) -> str:
    names = STATE_LABELS.get(task_name, ())
    return names[dim] if dim < len(names) else f"obs[{dim}] (raw units)"


def scatter(record: dict, suite, path) -> pathlib.Path:
    """Estimate vs oracle value of every target: per-trial points, mean ± SE over trials, the y = x line.

    record: a runner result (`name`, `estimates` [K, P], `metrics`). Writes `path` and returns it.
    """
    plt = _pyplot()
    estimates = np.asarray(record["estimates"], np.float64)
    oracle, oracle_se = suite.oracle_values, suite.oracle_se
    K = estimates.shape[0]
    mean = estimates.mean(0)
    se = estimates.std(0, ddof=1) / np.sqrt(K) if K > 1 else np.zeros_like(mean)
    fig, ax = plt.subplots(figsize=(5.5, 5.0), dpi=120)
    lo = float(min(oracle.min(), estimates.min()))
    hi = float(max(oracle.max(), estimates.max()))
    pad = 0.05 * (hi - lo or 1.0)
    ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], "k--", lw=1, label="y = x (perfect estimate)")
    ax.scatter(np.tile(oracle, K), estimates.ravel(), s=12, alpha=0.3, color="tab:blue", label=f"single trials ({K})")
    ax.errorbar(oracle, mean, xerr=oracle_se, yerr=se, fmt="o", color="tab:red", ms=5, capsize=3,
                label="mean ± SE over trials (x: oracle ± SE)")
    m = record["metrics"]
    ax.set_title(f"{record['name']}: Spearman {m['spearman']['mean']:.2f}, Log-RMSE {m['log_rmse']['mean']:.2f}, "
                 f"Regret@1 {m['regret_at_1']['mean']:.2f}", fontsize=10)
    horizon, gamma = suite.oracle.get("horizon"), suite.oracle.get("gamma")
    ax.set_xlabel(f"oracle value (discounted return, H = {horizon}, γ = {gamma})")
    ax.set_ylabel("estimated value (discounted return)")
    ax.set_xlim(lo - pad, hi + pad)
    ax.set_ylim(lo - pad, hi + pad)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def _masked(states, alive):
    """states [N, T, S] with rows after termination set to NaN (the terminal row itself is kept)."""
    shown = np.concatenate([np.ones_like(alive[:, :1]), alive[:, :-1]], axis=1) | alive
    return np.where(shown[..., None], states, np.nan)


def rollouts_beside_real(estimator, suite, key, path, *, n_samples: int = 4, dims=(0, 1, 2),
                         policy_index: int | None = None) -> pathlib.Path:
    """Generated rollouts of one target policy (`estimator.rollouts`) beside real environment rollouts of it.

    policy_index: which target (default the highest-valued one). Rows: the state dimensions `dims` (those below
    obs_dim); columns: real, generated; thin lines are `n_samples` rollouts, the thick line their mean over
    rollouts still alive. Real rollouts use `rollout_trajectories` over the generated length. Writes `path`.
    """
    from stitch_jax.envs.rollout import rollout_trajectories

    plt = _pyplot()
    p = suite.n_targets - 1 if policy_index is None else int(policy_index)
    params = jax.tree_util.tree_map(lambda x: x[p:p + 1], suite.target_params)
    k_gen, k_real = jax.random.split(key)
    generated = estimator.rollouts(params, k_gen)
    gen_states = np.asarray(generated.states)[0, :n_samples]
    gen_alive = np.asarray(generated.alive)[0, :n_samples]
    T = gen_states.shape[1]
    real = rollout_trajectories(suite.task, suite.policy, params, k_real, gen_states.shape[0], horizon=T)
    panels = (("real environment", _masked(np.asarray(real.states)[0], np.asarray(real.alive)[0])),
              (f"generated ({estimator.name})", _masked(gen_states, gen_alive)))
    dims = [d for d in dims if d < suite.task.obs_dim] or [0]
    fig, axes = plt.subplots(len(dims), 2, figsize=(10, 2.4 * len(dims) + 0.8), dpi=110, sharex=True,
                             sharey="row", squeeze=False)
    t = np.arange(T)
    for col, (title, states) in enumerate(panels):
        for row, d in enumerate(dims):
            ax = axes[row, col]
            for i in range(states.shape[0]):
                ax.plot(t, states[i, :, d], lw=0.8, alpha=0.6, color=f"C{i % 10}",
                        label="single rollouts" if i == 0 else None)
            with warnings.catch_warnings():  # steps where every rollout has terminated: NaN, not drawn
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(states[:, :, d], axis=0)
            ax.plot(t, mean, lw=2.2, color="black", label="mean over rollouts")
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel(state_label(suite.task.name, d))
            if row == 0:
                ax.set_title(title)
            if row == len(dims) - 1:
                ax.set_xlabel("time step t")
    axes[0, 1].legend(fontsize=8, loc="best")
    fig.suptitle(f"{suite.task.name}: target policy {p} (oracle value {suite.oracle_values[p]:.1f}), "
                 f"{states.shape[0]} rollouts each", fontsize=11)
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def value_bars(names, values: dict, path, *, true_values=None, ylabel: str = "estimated value") -> pathlib.Path:
    """Grouped bar chart: for every policy in `names` one bar per estimator, its mean ± SE as an error bar.

    values: {estimator name: (mean [P], se [P])}; true_values: optional (mean [P], se [P]) drawn as black
    markers with their own error bars. Non-finite SEs are drawn without error bars. Writes `path` and returns it.
    """
    plt = _pyplot()
    names = list(names)
    P, n = len(names), max(len(values), 1)
    width = 0.8 / n
    x = np.arange(P)
    fig, ax = plt.subplots(figsize=(max(5.5, 0.9 * P * (1 + 0.25 * n) + 1.5), 4.2), dpi=120)
    for i, (estimator, (mean, se)) in enumerate(values.items()):
        se = np.where(np.isfinite(se), se, 0.0)
        ax.bar(x - 0.4 + (i + 0.5) * width, mean, width, yerr=se, capsize=3, color=f"C{i % 10}", label=estimator)
    if true_values is not None:
        mean, se = true_values
        ax.errorbar(x, mean, yerr=se, fmt="D", color="black", ms=5, capsize=3, label="true value ± SE")
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xticks(x, names, rotation=30 if P > 6 else 0, ha="right" if P > 6 else "center")
    ax.set_ylabel(ylabel)
    ax.set_title("mean ± standard error over trials, per policy and estimator", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
