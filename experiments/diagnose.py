"""Diagnosis of STITCH-OPE's guided rollouts on one suite (issue #12): where and why generated rollouts of a target
policy depart from its real ones.

    PYTHONPATH=. python experiments/diagnose.py --task pendulum --denoiser runs/<run>/stitch/denoiser
    PYTHONPATH=. python experiments/diagnose.py --task hopper            # denoiser trained per the eval config

The estimator is built exactly as `stitch_jax.runner` builds it from the eval config (`fit.stitch`, `--set`
overrides, the run seed's keys), and its rollouts are regenerated with a traced copy of the DDPM chunk sampler
(`trace_chunk`: the same noise draw and operations as `stitch_jax.diffusion.sampler.sample_chunk`, reconstruction
guidance included, so the rollouts are the runner's trial 0 up to float rounding, which compounds over the chunks:
pendulum values agree within ~2) that records, per denoising step t (averaged over rows, weighted by the rollouts
alive when the chunk starts):

- `denoiser`: ‖U(μθ(x_t)) − U(x_t)‖ over action dims (raw units), the denoiser's own move of the actions;
- `guidance`: ‖guided m − U(μθ)‖ over action dims, the guidance step; `noise`: ‖σ_t z‖ over action dims (raw);
- `reconstruction_actions` / `reconstruction_states`: the reconstruction-guidance push (`reconstruction_scale` >
  0) over action dims / the states of rows 1..T−1, raw units;
- `beyond_clip`: fraction of action entries of U(μθ) with |a| ≥ 1 − 1e-6 (the tanh-Gaussian's clip: its
  log-density, hence its autodiff score, is flat there); `beyond_clip_guided`: the same after guidance;
- `score_beyond` / `score_inside`: mean |∇ₐ log π| of the target score on entries beyond / inside the clip;
  `zero_score`: fraction of entries whose target score is exactly 0;
- `unhealthy`: fraction of rows 1..T−1 whose posterior-mean state fails the task's termination predicate.

Beside them, per target: real environment rollouts of the same policy (`rollout_trajectories`), generated vs real
value, per-step rewards, state/action mean ± std over time, rollout lengths, the termination clause that trips
(`stitch_jax.envs.mjx_tasks.termination_clauses`, where the task has them), the chunk position of the terminating
row and the noise level from which it stayed unhealthy, the gap |a − mean_action(s)| and log π(a|s) of generated
vs real (state, action) pairs, and the fraction of generated rows outside the dataset's state range. Two probes
of the denoiser itself: its value when every action is set to the target's mean action at every denoising step
(`mean_action_values`: the most action guidance can do), and its state error when given the real action sequence
of windows of a policy's own rollouts (`action_replay_error`: each target's and the behavior's real rollouts, and
each target's generated rollouts, whose error measures how far guidance left the generated states from those
the denoiser makes for the generated actions), and, for tasks whose env state follows from the observation
(pendulum), the error of every generated transition against the real environment step (`transition_error`).

Writes `--out` (default experiments/results/diagnosis/<task>/): summary.json, summary.md, arrays.npz and the
figures values.png, rewards.png, states.png, guidance.png, clip.png, policy_gap.png, replay.png and, where the
task terminates, termination.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax import paths, runner
from stitch_jax.diffusion.guidance import GuidanceConfig, guide_actions
from stitch_jax.diffusion.losses import denoise_mean
from stitch_jax.diffusion.reconstruction import reconstruction_step
from stitch_jax.diffusion.stitching import Rollouts, discounted_returns, num_chunks
from stitch_jax.envs.mjx_tasks import termination_clauses
from stitch_jax.policies.gaussian import ACTION_CLIP

STEP_STATS = ("denoiser", "guidance", "noise", "beyond_clip", "beyond_clip_guided", "score_beyond", "score_inside",
              "zero_score", "unhealthy", "reconstruction_actions", "reconstruction_states")
"""Per-denoising-step statistics recorded by `trace_chunk` (see the module doc)."""


def _row_norm(x):
    return jnp.linalg.norm(x, axis=-1)


def trace_chunk(diffusion, cond_states, key, target_score, behavior_score, guidance, is_terminal=None, x0_bounds=None):
    """`sample_chunk` (DDPM) with a record of every denoising step; `x0_bounds [2, S+A]` (raw) clips x̂₀ as the
    sampler's `clip_denoised` does (None: no clip).

    Returns (window [n, T, S+A] raw, equal to `sample_chunk`'s for the same key; stats {name: [D, n]} in loop order
    (entry k is step t = D−1−k), each averaged over the chunk's rows; `score_beyond` / `score_inside` as sums
    with their entry counts `count_beyond` / `count_inside`; onset [n, T−1] int32: for rows 1..T−1, the step t
    from which the row's posterior-mean state stayed unhealthy to the end (−1 for rows healthy at the end)).
    """
    S, A = diffusion.obs_dim, diffusion.act_dim
    T, D = diffusion.config.horizon, diffusion.config.n_diffusion_steps
    n = cond_states.shape[0]
    normalizer = diffusion.normalizer
    cond = normalizer.take(0, S).normalize(cond_states)
    act_std = normalizer.std[S:]
    model, params, schedule = diffusion.model, diffusion.params, diffusion.schedule

    def condition(x):
        return x.at[:, 0, :S].set(cond)

    reconstruct = guidance.enabled and guidance.reconstruction_scale > 0
    x0_clip = None if x0_bounds is None else normalizer.normalize(jnp.asarray(x0_bounds, jnp.float32))
    if reconstruct and x0_clip is not None:
        raise ValueError("x̂₀ clipping is not implemented with reconstruction guidance (as in the sampler)")
    if guidance.enabled and guidance.guide_x0:
        raise ValueError("trace_chunk does not trace GuidanceConfig.guide_x0 (guidance of x̂₀); diagnose without it")

    def step(x, inputs):
        t, z = inputs
        if reconstruct:
            mu, sigma, push = reconstruction_step(diffusion, x, t, cond_states, target_score, behavior_score, guidance)
        else:
            mu, sigma = denoise_mean(model, params, schedule, x, jnp.full((n,), t, jnp.int32),
                                     diffusion.config.predict_epsilon, x0_clip=x0_clip)
            push = jnp.zeros_like(mu)
        raw_mu = normalizer.unnormalize(mu)
        raw_x = normalizer.unnormalize(x)
        m = raw_mu
        if guidance.enabled:
            m = guide_actions(guidance, raw_mu, cond_states, S, target_score, behavior_score, t, D)
            mu = normalizer.normalize(m)
        if reconstruct:
            mu = mu + push
        at = raw_mu.at[:, 0, :S].set(cond_states)
        gp = target_score(at[..., :S], at[..., S:]) if target_score is not None else jnp.zeros_like(at[..., S:])
        noise = jnp.where(t > 0, sigma, 0.0) * z
        beyond = jnp.abs(raw_mu[..., S:]) >= ACTION_CLIP
        stats = {
            "denoiser": _row_norm(raw_mu[..., S:] - raw_x[..., S:]).mean(-1),
            "guidance": _row_norm(m[..., S:] - raw_mu[..., S:]).mean(-1),
            "noise": _row_norm(noise[..., S:] * act_std).mean(-1),
            "beyond_clip": beyond.mean((-1, -2)),
            "beyond_clip_guided": (jnp.abs(m[..., S:]) >= ACTION_CLIP).mean((-1, -2)),
            "score_beyond": jnp.where(beyond, jnp.abs(gp), 0.0).sum((-1, -2)),
            "count_beyond": beyond.sum((-1, -2)).astype(jnp.float32),
            "score_inside": jnp.where(beyond, 0.0, jnp.abs(gp)).sum((-1, -2)),
            "count_inside": (~beyond).sum((-1, -2)).astype(jnp.float32),
            "zero_score": (gp == 0.0).mean((-1, -2)),
            "reconstruction_actions": _row_norm(push[..., S:] * act_std).mean(-1),
            "reconstruction_states": _row_norm(push[:, 1:, :S] * normalizer.std[:S]).mean(-1),
        }
        if is_terminal is None:
            unhealthy = jnp.zeros((n, T - 1), bool)
        else:
            unhealthy = is_terminal(raw_mu[:, 1:, :S])
        stats["unhealthy"] = unhealthy.mean(-1)
        return condition(mu + noise), (stats, unhealthy)

    z = jax.random.normal(key, (D + 1, n, T, S + A), jnp.float32)
    levels = jnp.arange(D - 1, -1, -1, dtype=jnp.int32)
    x, (stats, unhealthy) = jax.lax.scan(step, condition(z[0]), (levels, z[1:]))
    window = normalizer.unnormalize(x).at[:, 0, :S].set(cond_states)
    # trailing run of unhealthy steps [n, T-1]: the row became unhealthy for good at t = run − 1
    run = jnp.cumprod(unhealthy[::-1], axis=0).sum(0)
    onset = jnp.where(unhealthy[-1], run - 1, -1).astype(jnp.int32)
    return window, stats, onset


def trace_stitch(diffusion, init_states, key, T_gen: int, target_score, behavior_score, guidance,
                 is_terminal=None, x0_bounds=None):
    """`stitch` with `trace_chunk`: the same rollouts for the same key, plus a record of where they end.

    Returns (Rollouts, stats {name: [C, D]} summed over the samples alive at each chunk's start, weights [C] (how
    many), terminal_position [N] (chunk position 1..T−1 at which the terminating row was generated, 0 for the
    initial state, −1 if the rollout never ends), terminal_onset [N] (the step t from which that row stayed
    unhealthy, −1 when the rollout never ends or ends on its initial state)).
    """
    S, T = diffusion.obs_dim, diffusion.config.horizon
    n = init_states.shape[0]

    def chunk(carry, inputs):
        cond, alive, cond_onset, first = carry
        chunk_key = inputs
        window, stats, onset = trace_chunk(diffusion, cond, chunk_key, target_score, behavior_score, guidance,
                                           is_terminal, x0_bounds)
        rows = window[:, :T - 1]
        healthy = (jnp.ones(rows.shape[:2], bool) if is_terminal is None
                   else jnp.logical_not(is_terminal(rows[..., :S])))
        alive_rows = jnp.logical_and(alive[:, None], jnp.cumprod(healthy, axis=1).astype(bool))
        still_alive = alive_rows[:, -1]
        next_cond = jnp.where(still_alive[:, None], window[:, T - 1, :S], init_states)
        ends = alive & ~still_alive
        row = jnp.argmax(~alive_rows, axis=1)  # stored row of termination (0: the conditioning state)
        position = jnp.where(row == 0, jnp.where(first, 0, T - 1), row)
        row_onset = jnp.where(row == 0, cond_onset, jnp.take_along_axis(onset, jnp.maximum(row - 1, 0)[:, None],
                                                                        axis=1)[:, 0])
        weight = alive.astype(jnp.float32)
        summed = {k: jnp.einsum("dn,n->d", v, weight) for k, v in stats.items()}
        carry = (next_cond, still_alive, jnp.where(still_alive, onset[:, -1], -1), jnp.zeros((), bool))
        return carry, (rows, alive_rows, summed, weight.sum(), jnp.where(ends, position, -1),
                       jnp.where(ends, row_onset, -1))

    carry = (init_states, jnp.ones((n,), bool), jnp.full((n,), -1, jnp.int32), jnp.ones((), bool))
    keys = jax.random.split(key, num_chunks(T_gen, T))
    _, (rows, alive, stats, weights, position, onset) = jax.lax.scan(chunk, carry, keys)
    rows = jnp.swapaxes(rows, 0, 1).reshape(n, -1, rows.shape[-1])[:, :T_gen]
    alive = jnp.swapaxes(alive, 0, 1).reshape(n, -1)[:, :T_gen]
    rollouts = Rollouts(states=rows[..., :S], actions=rows[..., S:], alive=alive)
    # a rollout whose termination falls past T_gen (in the last chunk's unused rows) does not end
    ended = ~alive[:, -1]
    return (rollouts, stats, weights, jnp.where(ended, position.max(0), -1), jnp.where(ended, onset.max(0), -1))


def traced_program(estimator):
    """A jitted `fn(target_params [P, ...], keys [P, 2])` -> per-policy traced rollouts, rewards and records."""
    est = estimator
    sampler = getattr(est, "sampler", None)
    if sampler is not None and getattr(sampler, "method", "ddpm") != "ddpm":
        raise ValueError(f"the traced sampler reproduces DDPM chunks only; this estimator samples with {sampler}")
    x0_bounds = sampler.x0_bounds if sampler is not None and sampler.clip_denoised else None
    rebuild = est._program_state()[1]

    def one(model_arrays, dynamic, params, key):
        models = rebuild(model_arrays)
        diffusion, reward = models[:2]
        guidance, gamma = dynamic[0], dynamic[-1]
        init, k_stitch, target_score, behavior_score = est.stitch_inputs(models, params, key)
        rollouts, stats, weights, position, onset = trace_stitch(diffusion, init, k_stitch, est.T_gen, target_score,
                                                                 behavior_score, guidance, est.is_terminal,
                                                                 x0_bounds)
        rewards = reward.predict(rollouts.states, rollouts.actions)
        returns = discounted_returns(rewards, rollouts.alive, gamma, reference=est.returns == "reference")
        return dict(rollouts=rollouts, rewards=rewards, returns=returns, stats=stats, weights=weights,
                    position=position, onset=onset)

    program = jax.jit(lambda m, d, p, k: jax.vmap(lambda pp, kk: one(m, d, pp, kk))(p, k))
    return lambda target_params, key: program(*_trial0_args(est, target_params, key))


def _trial0_args(est, target_params, key):
    model_arrays, dynamic, target_params, keys = est._args(target_params, key, 1)
    return model_arrays, dynamic, target_params, keys[0]


# ---------------------------------------------------------------------------------------------- statistics
def masked_moments(x, mask):
    """Mean and std over axis 1 (samples) of x [P, N, T, C] where mask [P, N, T]; NaN where no sample counts."""
    w = mask[..., None].astype(np.float64)
    x = np.where(mask[..., None], x, 0.0)
    count = w.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (x * w).sum(1) / count
        var = (((x - mean[:, None]) ** 2) * w).sum(1) / count
    return mean, np.sqrt(var)


def lengths(alive):
    """Rollout lengths [..., N]: the index of the first not-alive row (T when alive throughout)."""
    return alive.sum(-1)


def clause_counts(clauses_fn, states, alive):
    """{clause: count over rollouts} of the clauses true at the terminating state of each ended rollout.

    states [M, T, S]: row L (the first not-alive row) is the state the rollout ended on."""
    L = lengths(alive)
    ended = L < states.shape[1]
    if clauses_fn is None or not ended.any():
        return {}
    final = states[np.nonzero(ended)[0], L[ended]]
    return {name: int(np.asarray(flag).sum()) for name, flag in clauses_fn(final).items()}


def policy_gap(policy, params, states, actions, mask):
    """Per target [P]: mean |a − mean_action(s)| and mean log π(a|s) over rows with mask (states [P, N, T, S])."""
    states = np.where(mask[..., None], states, 0.0).astype(np.float32)
    actions = np.where(mask[..., None], actions, 0.0).astype(np.float32)
    mean_act = jax.vmap(policy.mean_action)(params, jnp.asarray(states))
    logp = jax.vmap(policy.log_prob)(params, jnp.asarray(states), jnp.asarray(actions))
    gap = np.where(mask, np.abs(np.asarray(mean_act) - actions).mean(-1), 0.0)
    logp = np.where(mask, np.asarray(logp), 0.0)
    count = mask.sum((1, 2))
    return gap.sum((1, 2)) / count, logp.sum((1, 2)) / count


def step_summary(stats, weights):
    """{name: [P, D] in step order t = D−1 .. 0} averaged over chunks and alive samples."""
    total = weights.sum(1)[:, None]
    out = {k: stats[k].sum(1) / total for k in STEP_STATS if k not in ("score_beyond", "score_inside")}
    with np.errstate(invalid="ignore", divide="ignore"):
        out["score_beyond"] = stats["score_beyond"].sum(1) / stats["count_beyond"].sum(1)
        out["score_inside"] = stats["score_inside"].sum(1) / stats["count_inside"].sum(1)
    return out


REPLACE_ACTIONS = GuidanceConfig(action_scale=1.0, ratio=0.0, use_neg_grad=False, normalize_grad=False, clamp=False)
"""With the score `a* − a`, one guide sets the actions to a* exactly at every denoising step (action inpainting)."""


def real_windows(states, actions, alive, T: int, n_windows: int, seed: int = 0):
    """`n_windows` windows of T consecutive alive rows, drawn uniformly from real rollouts `[N, H, ...]` of one
    policy: (states [M, T, S], actions [M, T, A]); M = 0 when no rollout has T alive rows."""
    L = lengths(alive)
    starts = [(i, t) for i in range(states.shape[0]) for t in range(max(int(L[i]) - T + 1, 0))]
    if not starts:
        return states[:0, :T], actions[:0, :T]
    pick = np.random.default_rng(seed).integers(0, len(starts), n_windows)
    idx = np.array([starts[k] for k in pick])
    rows = idx[:, 1:2] + np.arange(T)[None]
    return states[idx[:, :1], rows], actions[idx[:, :1], rows]


def action_replay_error(diffusion, states, actions, key, obs_std):
    """The denoiser's state error when it is given a real action sequence: windows `states [M, T, S]`,
    `actions [M, T, A]` (raw), row 0's state conditioned and every action inpainted at every denoising step
    (`REPLACE_ACTIONS`); returns the mean over windows and state dims of |ŝ − s| / obs_std per row `[T]`
    (row 0 is 0: conditioned)."""
    from stitch_jax.diffusion.sampler import sample_chunk

    actions = jnp.asarray(actions)
    window = sample_chunk(diffusion, jnp.asarray(states[:, 0]), key, lambda obs, act: actions - act, None,
                          REPLACE_ACTIONS)
    err = jnp.abs(window[..., :diffusion.obs_dim] - states) / obs_std
    return err.mean((0, 2))


def replay_errors(diffusion, rollouts, obs_std, key, n_windows: int = 256) -> np.ndarray:
    """`action_replay_error` of windows drawn from each of the rollout sets `[(states [N, H, S], actions [N, H, A],
    alive [N, H])]` -> `[len(rollouts), T]` (a NaN row for a set without a full window)."""
    T = diffusion.config.horizon
    run = jax.jit(action_replay_error)
    out = []
    for i, (states, actions, alive) in enumerate(rollouts):
        st, ac = real_windows(np.asarray(states), np.asarray(actions), np.asarray(alive), T, n_windows, seed=i)
        out.append(np.asarray(run(diffusion, st, ac, jax.random.fold_in(key, i), obs_std)) if len(st)
                   else np.full(T, np.nan))
    return np.stack(out)


def _pendulum_state(obs):
    from stitch_jax.envs.pendulum import PendulumState

    zero = jnp.zeros((), jnp.float32)
    return PendulumState(jnp.arctan2(obs[1], obs[0]), obs[2], obs, zero, zero)


STATE_FROM_OBS = {"pendulum": _pendulum_state}
"""Tasks whose env state is a function of the observation: `fn(obs [S]) -> EnvState` for `transition_error`."""


def transition_error(task, states, actions, alive, obs_std):
    """Per target `[P]`: mean over alive transitions and state dims of |s_{t+1} − step(s_t, a_t)| / obs_std, the
    generated transitions checked against the real environment (tasks in `STATE_FROM_OBS`; None otherwise).
    states `[P, N, H, S]`, actions `[P, N, H, A]`, alive `[P, N, H]`."""
    if task.name not in STATE_FROM_OBS:
        return None
    S, A = states.shape[-1], actions.shape[-1]
    env = jax.vmap(STATE_FROM_OBS[task.name])(jnp.asarray(states[..., :-1, :].reshape(-1, S)))
    nxt = np.asarray(jax.vmap(task.step)(env, jnp.asarray(actions[..., :-1, :].reshape(-1, A))).obs)
    err = (np.abs(nxt.reshape(states[..., 1:, :].shape) - states[..., 1:, :]) / obs_std).mean(-1)
    counted = alive[..., 1:]
    return np.where(counted, err, 0.0).sum((1, 2)) / counted.sum((1, 2))


def mean_action_values(est, suite, key):
    """Per target: STITCH's value with every action set to the target's mean action at every denoising step (the
    strongest action guidance there is; `[P]`), for policies with `mean_action`."""
    from stitch_jax.estimators.stitch import StitchOPE

    replace = StitchOPE(est.diffusion, est.reward, est.target_policy, guidance=REPLACE_ACTIONS, T_gen=est.T_gen,
                        n_samples=est.n_samples, gamma=est.gamma, task=est.task, is_terminal=est.is_terminal,
                        score_mode="reference", returns=est.returns)
    return replace.estimate(suite.target_params, key)[0]


# ---------------------------------------------------------------------------------------------- the run
def build_estimator(config, data, suite, work_dir, progress):
    """StitchOPE from `config["fit"]["stitch"]` as the runner builds it (`fit_keywords`, oracle horizon / γ)."""
    from stitch_jax.estimators.stitch import StitchOPE

    settings = config["fit"].get("stitch", {})
    kwargs, _ = runner.fit_keywords("stitch", settings, data, config["seed"], pathlib.Path(work_dir), progress)
    kwargs = {**runner._horizon_keywords(StitchOPE, suite.oracle, kwargs), **kwargs}
    return StitchOPE.fit(data, suite.policy, runner.estimator_key(config["seed"], "stitch", "fit"), task=suite.task,
                         behavior=(suite.policy, suite.behavior_params), progress=progress, **kwargs)


def diagnose(config, out, *, work_dir, n_real=None, progress=True, log=print) -> dict:
    """Run the diagnosis of `config` (an eval config with fit.stitch) and write it to `out`; returns the summary."""
    from stitch_jax.envs.rollout import rollout_trajectories
    from stitch_jax.suites.load import load_suite

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    suite = load_suite(config["task"], config["suite_root"])
    data = runner.config_dataset(suite, config)
    started = time.perf_counter()
    est = build_estimator(config, data, suite, work_dir, progress)
    log(f"[diagnose] fitted StitchOPE in {time.perf_counter() - started:.1f} s")
    key = runner.estimator_key(config["seed"], "stitch", "estimate")
    started = time.perf_counter()
    gen = jax.device_get(traced_program(est)(suite.target_params, key))
    gen_s = time.perf_counter() - started
    log(f"[diagnose] traced rollouts of {suite.n_targets} targets in {gen_s:.1f} s")
    n_real = est.n_samples if n_real is None else int(n_real)
    real = jax.device_get(rollout_trajectories(suite.task, suite.policy, suite.target_params,
                                               runner.estimator_key(config["seed"], "stitch", "figures"), n_real,
                                               horizon=est.T_gen))
    behavior_params = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], suite.behavior_params)
    behavior_real = jax.device_get(rollout_trajectories(suite.task, suite.policy, behavior_params,
                                                        runner.estimator_key(config["seed"], "stitch", "figures"),
                                                        n_real, horizon=est.T_gen))
    obs_std = np.maximum(data.observations.std(0), 1e-6)
    P = suite.n_targets
    sets = [(real.states[p], real.actions[p], real.alive[p]) for p in range(P)]
    sets += [(behavior_real.states[0], behavior_real.actions[0], behavior_real.alive[0])]
    sets += [(gen["rollouts"].states[p], gen["rollouts"].actions[p], gen["rollouts"].alive[p]) for p in range(P)]
    errors = replay_errors(est.diffusion, sets, obs_std, key)
    replay = {"targets": errors[:P], "behavior": errors[P], "generated": errors[P + 1:]}
    started = time.perf_counter()
    mean_values = np.asarray(mean_action_values(est, suite, key))
    log(f"[diagnose] mean-action values in {time.perf_counter() - started:.1f} s")
    summary = summarize(est, suite, data, gen, real)
    model_error = transition_error(suite.task, np.asarray(gen["rollouts"].states), np.asarray(gen["rollouts"].actions),
                                   np.asarray(gen["rollouts"].alive), obs_std)
    for p, r in enumerate(summary["targets"]):
        r["transition_error"] = None if model_error is None else float(model_error[p])
        r["mean_action_value"] = float(mean_values[p])
        r["replay_error"] = float(np.nanmean(replay["targets"][p][1:]))
        r["self_consistency_error"] = float(np.nanmean(replay["generated"][p][1:]))
    summary["replay_error_behavior"] = float(replay["behavior"][1:].mean())
    summary["replay_error_rows"] = {k: v.tolist() for k, v in replay.items()}
    summary["settings"] = {"config": config, "n_samples": est.n_samples, "n_real": n_real, "T_gen": est.T_gen,
                           "gamma": est.gamma, "generate_s": gen_s,
                           "guidance": {f.name: getattr(est.guidance, f.name)
                                        for f in dataclasses.fields(est.guidance)},
                           "denoiser": {"horizon": est.diffusion.config.horizon,
                                        "n_diffusion_steps": est.diffusion.config.n_diffusion_steps}}
    write(out, summary, gen, real, suite, est, config["figures"]["rollout_dims"])
    return summary


def summarize(est, suite, data, gen, real) -> dict:
    """The JSON-ready summary (per target, per denoising step) of traced rollouts `gen` and real ones `real`."""
    P = suite.n_targets
    S = suite.task.obs_dim
    clauses_fn = termination_clauses(suite.task.name)
    g_states, g_actions = np.asarray(gen["rollouts"].states), np.asarray(gen["rollouts"].actions)
    g_alive = np.asarray(gen["rollouts"].alive)
    r_states, r_actions, r_alive = (np.asarray(real.states), np.asarray(real.actions), np.asarray(real.alive))
    discount = est.gamma ** np.arange(est.T_gen)
    real_values = (np.where(r_alive, np.asarray(real.rewards), 0.0) * discount).sum(-1)
    g_gap, g_logp = policy_gap(suite.policy, suite.target_params, g_states, g_actions, g_alive)
    r_gap, r_logp = policy_gap(suite.policy, suite.target_params, r_states, r_actions, r_alive)
    lo, hi = data.observations.min(0), data.observations.max(0)
    outside = ((g_states < lo) | (g_states > hi)).any(-1)
    steps = step_summary({k: np.asarray(v) for k, v in gen["stats"].items()}, np.asarray(gen["weights"]))
    D = est.diffusion.config.n_diffusion_steps
    T = est.diffusion.config.horizon
    targets = []
    for p in range(P):
        g_len, r_len = lengths(g_alive[p]), lengths(r_alive[p])
        pos, onset = np.asarray(gen["position"][p]), np.asarray(gen["onset"][p])
        final_beyond = (np.abs(g_actions[p]) >= ACTION_CLIP).any(-1)
        targets.append({
            "target": p, "oracle": float(suite.oracle_values[p]), "estimate": float(np.mean(gen["returns"][p])),
            "estimate_se": float(np.std(gen["returns"][p], ddof=1) / np.sqrt(g_alive.shape[1])),
            "real_value": float(real_values[p].mean()),
            "real_value_se": float(real_values[p].std(ddof=1) / np.sqrt(real_values.shape[1])),
            "length_gen_mean": float(g_len.mean()), "length_real_mean": float(r_len.mean()),
            "terminated_gen": float((g_len < est.T_gen).mean()), "terminated_real": float((r_len < est.T_gen).mean()),
            "clauses_gen": clause_counts(clauses_fn, g_states[p], g_alive[p]),
            "clauses_real": clause_counts(clauses_fn, r_states[p], r_alive[p]),
            "terminal_position_hist": np.bincount(pos[pos >= 0], minlength=T).tolist(),
            "terminal_onset_hist": np.bincount(onset[onset >= 0], minlength=D).tolist(),
            "action_gap_gen": float(g_gap[p]), "action_gap_real": float(r_gap[p]),
            "logp_gen": float(g_logp[p]), "logp_real": float(r_logp[p]),
            "final_actions_beyond_clip": float((final_beyond & g_alive[p]).sum() / g_alive[p].sum()),
            "rows_outside_data_range": float((outside[p] & g_alive[p]).sum() / g_alive[p].sum()),
            "action_abs_mean_gen": float(np.abs(g_actions[p])[g_alive[p]].mean()),
            "action_abs_mean_real": float(np.abs(r_actions[p])[r_alive[p]].mean()),
            "guidance_over_denoiser": float(np.nanmean(steps["guidance"][p] / steps["denoiser"][p])),
            "max_beyond_clip_per_step": float(steps["beyond_clip"][p].max()),
            "zero_score_mean": float(steps["zero_score"][p].mean()),
        })
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        step_lists = {k: [[None if not np.isfinite(x) else float(x) for x in row] for row in v]
                      for k, v in steps.items()}
    return {"task": suite.task.name, "obs_dim": S, "act_dim": suite.task.act_dim,
            "behavior_value": float(suite.behavior_value), "terminates": est.is_terminal is not None
            and clauses_fn is not None, "clauses": None if clauses_fn is None else list(
                clauses_fn(np.zeros((1, S), np.float32))), "targets": targets,
            "per_step": {"t": list(range(D - 1, -1, -1)), **step_lists}}


# ---------------------------------------------------------------------------------------------- outputs
def _shown(p_order, P):
    """Targets drawn in the per-target curves: worst, middle, second best and best by oracle value."""
    picks = [p_order[0], p_order[P // 2], p_order[-2], p_order[-1]] if P >= 4 else list(p_order)
    return list(dict.fromkeys(int(p) for p in picks))


def write(out, summary, gen, real, suite, est, dims) -> None:
    """summary.json, summary.md, arrays.npz and the figures into `out`."""
    from stitch_jax.figures import _pyplot, state_label

    plt = _pyplot()
    out = pathlib.Path(out)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    g_states, g_actions = np.asarray(gen["rollouts"].states), np.asarray(gen["rollouts"].actions)
    g_alive, g_rewards = np.asarray(gen["rollouts"].alive), np.asarray(gen["rewards"])
    r_states, r_actions, r_alive = np.asarray(real.states), np.asarray(real.actions), np.asarray(real.alive)
    r_rewards = np.where(r_alive, np.asarray(real.rewards), 0.0)
    g_rows = np.concatenate([g_states, g_actions], -1)
    r_rows = np.concatenate([r_states, r_actions], -1)
    g_mean, g_std = masked_moments(g_rows, g_alive)
    r_mean, r_std = masked_moments(r_rows, r_alive)
    g_rew = (np.where(g_alive, g_rewards, 0.0)).mean(1)
    r_rew = (r_rewards * r_alive).mean(1)
    np.savez_compressed(out / "arrays.npz", gen_mean=g_mean, gen_std=g_std, real_mean=r_mean, real_std=r_std,
                        gen_reward=g_rew, real_reward=r_rew, gen_alive=g_alive.mean(1), real_alive=r_alive.mean(1),
                        gen_returns=np.asarray(gen["returns"]))
    P, S, A = suite.n_targets, suite.task.obs_dim, suite.task.act_dim
    order = np.argsort(suite.oracle_values)
    shown = _shown(order, P)
    t = np.arange(g_rew.shape[1])
    name = suite.task.name
    targets = summary["targets"]

    # values: generated vs real vs oracle
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=110)
    oracle = np.array([r["oracle"] for r in targets])
    ax.errorbar(oracle, [r["estimate"] for r in targets], yerr=[r["estimate_se"] for r in targets], fmt="o",
                label="generated (STITCH trial 0)")
    ax.errorbar(oracle, [r["real_value"] for r in targets], yerr=[r["real_value_se"] for r in targets], fmt="s",
                mfc="none", label=f"real rollouts (n = {r_alive.shape[1]})")
    ax.plot(oracle, [r["mean_action_value"] for r in targets], "x", ms=8,
            label="generated, actions := target mean action")
    lims = [min(oracle.min(), ax.get_ylim()[0]), max(oracle.max(), ax.get_ylim()[1])]
    ax.plot(lims, lims, "k--", lw=1, label="y = x")
    ax.axhline(summary["behavior_value"], color="gray", lw=0.8, ls=":", label="behavior value")
    ax.set_xlabel("oracle value")
    ax.set_ylabel("value")
    ax.set_title(f"{name}: value per target")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, out / "values.png", plt)

    # per-step rewards and alive fraction
    fig, axes = plt.subplots(2, len(shown), figsize=(3.6 * len(shown), 5.6), dpi=110, squeeze=False, sharex=True)
    for col, p in enumerate(shown):
        axes[0, col].plot(t, r_rew[p], label="real")
        axes[0, col].plot(t, g_rew[p], label="generated")
        axes[0, col].set_title(f"target {p} (oracle {oracle[p]:.1f})", fontsize=9)
        axes[1, col].plot(t, r_alive[p].mean(0), label="real")
        axes[1, col].plot(t, g_alive[p].mean(0), label="generated")
        axes[1, col].set_ylim(-0.02, 1.02)
        axes[1, col].set_xlabel("time step")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("mean reward (0 after the end)")
    axes[1, 0].set_ylabel("fraction alive")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{name}: per-step reward, generated vs real", fontsize=11)
    _save(fig, out / "rewards.png", plt)

    # state / action mean ± std over time
    cols = [d for d in dims if d < S][:4] + [S + a for a in range(min(A, 3))]
    fig, axes = plt.subplots(len(cols), len(shown), figsize=(3.6 * len(shown), 2.1 * len(cols) + 0.8), dpi=110,
                             squeeze=False, sharex=True)
    for col, p in enumerate(shown):
        for row, c in enumerate(cols):
            ax = axes[row, col]
            for label, mean, std, color in (("real", r_mean, r_std, "C0"), ("generated", g_mean, g_std, "C1")):
                ax.plot(t, mean[p, :, c], color=color, label=label)
                ax.fill_between(t, mean[p, :, c] - std[p, :, c], mean[p, :, c] + std[p, :, c], color=color,
                                alpha=0.2)
            if c >= S:
                ax.axhline(1.0, color="k", lw=0.6, ls=":")
                ax.axhline(-1.0, color="k", lw=0.6, ls=":")
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel(state_label(name, c) if c < S else f"action {c - S}", fontsize=8)
            if row == 0:
                ax.set_title(f"target {p} (oracle {oracle[p]:.1f})", fontsize=9)
        axes[-1, col].set_xlabel("time step")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{name}: mean ± std over alive rollouts, generated vs real", fontsize=11)
    _save(fig, out / "states.png", plt)

    # guidance vs denoiser update per denoising step
    per = {k: np.array([[np.nan if x is None else x for x in row] for row in v])
           for k, v in summary["per_step"].items() if k != "t"}
    steps_t = np.array(summary["per_step"]["t"])
    fig, axes = plt.subplots(1, len(shown), figsize=(3.6 * len(shown), 3.6), dpi=110, squeeze=False, sharey=True)
    for col, p in enumerate(shown):
        ax = axes[0, col]
        for key, label in (("denoiser", "denoiser update ‖μθ − x_t‖"), ("guidance", "guidance step"),
                           ("noise", "noise σ_t‖z‖"), ("reconstruction_actions", "reconstruction push (actions)"),
                           ("reconstruction_states", "reconstruction push (states)")):
            if np.nanmax(per[key][p]) > 0:
                ax.plot(steps_t, per[key][p], label=label)
        ax.set_yscale("log")
        ax.invert_xaxis()
        ax.set_xlabel("denoising step t (sampling runs left to right)")
        ax.set_title(f"target {p} (oracle {oracle[p]:.1f})", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("action-row norm (raw units)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{name}: guidance step vs the denoiser's own update", fontsize=11)
    _save(fig, out / "guidance.png", plt)

    # beyond the tanh clip
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), dpi=110)
    cmap = plt.get_cmap("viridis")
    rank = np.argsort(np.argsort(oracle))
    for p in range(P):
        color = cmap(rank[p] / max(P - 1, 1))
        axes[0].plot(steps_t, per["beyond_clip"][p], color=color, label=f"target {p}")
        axes[1].plot(steps_t, per["score_beyond"][p], color=color, ls="--")
        axes[1].plot(steps_t, per["score_inside"][p], color=color)
    axes[0].set_ylabel("fraction of actions |a| ≥ 1 (before guidance)")
    axes[1].set_ylabel("mean |target score| (solid inside, dashed beyond)")
    axes[1].set_yscale("symlog", linthresh=1e-3)
    for ax in axes[:2]:
        ax.invert_xaxis()
        ax.set_xlabel("denoising step t")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6, ncol=2)
    axes[2].bar(np.arange(P), [r["final_actions_beyond_clip"] for r in targets], color=[
        cmap(rank[p] / max(P - 1, 1)) for p in range(P)])
    axes[2].set_xlabel("target")
    axes[2].set_ylabel("final generated rows with |a| ≥ 1")
    axes[2].grid(alpha=0.3)
    fig.suptitle(f"{name}: guided actions past the tanh clip (zero autodiff score) — colour: oracle rank",
                 fontsize=11)
    _save(fig, out / "clip.png", plt)

    # policy consistency of generated actions
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
    x = np.arange(P)
    for ax, key, label in ((axes[0], "action_gap", "mean |a − mean_action(s)|"), (axes[1], "logp", "mean log π(a|s)")):
        ax.bar(x - 0.2, [r[f"{key}_real"] for r in targets], 0.4, label="real")
        ax.bar(x + 0.2, [r[f"{key}_gen"] for r in targets], 0.4, label="generated")
        ax.set_xlabel("target")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{name}: do generated actions follow the target policy?", fontsize=11)
    _save(fig, out / "policy_gap.png", plt)

    # the denoiser's state error given real action sequences
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.9), dpi=110)
    rows = np.array(summary["replay_error_rows"]["targets"])
    for p in range(P):
        axes[0].plot(np.arange(rows.shape[1]), rows[p], color=cmap(rank[p] / max(P - 1, 1)), label=f"target {p}")
    axes[0].plot(np.arange(rows.shape[1]), summary["replay_error_rows"]["behavior"], "k--", lw=2, label="behavior")
    axes[0].set_xlabel("row of the window (0 = conditioning state)")
    axes[0].set_ylabel("mean |ŝ − s| / data std")
    axes[0].legend(fontsize=6, ncol=2)
    axes[1].plot(oracle, [r["replay_error"] for r in targets], "o", label="windows of real rollouts")
    axes[1].plot(oracle, [r["self_consistency_error"] for r in targets], "s", mfc="none",
                 label="windows of generated rollouts (self-consistency)")
    axes[1].axhline(summary["replay_error_behavior"], color="k", ls="--", label="behavior (real)")
    axes[1].set_xlabel("oracle value of the target")
    axes[1].set_ylabel("mean state error, rows 1..T−1")
    axes[1].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"{name}: denoiser's states given the real actions of a policy's own rollouts (action inpainting)",
                 fontsize=11)
    _save(fig, out / "replay.png", plt)

    if summary["terminates"]:
        _termination_figure(out, summary, gen, real, est, plt)
    (out / "summary.md").write_text(markdown(summary))


def _termination_figure(out, summary, gen, real, est, plt) -> None:
    targets = summary["targets"]
    P = len(targets)
    g_len = lengths(np.asarray(gen["rollouts"].alive))
    r_len = lengths(np.asarray(real.alive))
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), dpi=110)
    bins = np.linspace(0, est.T_gen, 33)
    for p in _shown(np.argsort([r["oracle"] for r in targets]), P):
        axes[0, 0].hist(g_len[p], bins, histtype="step", lw=1.5, label=f"gen {p}")
        axes[0, 0].hist(r_len[p], bins, histtype="step", lw=1.0, ls="--", label=f"real {p}")
    axes[0, 0].set_xlabel("rollout length (termination step)")
    axes[0, 0].legend(fontsize=7, ncol=2)
    names = summary["clauses"]
    x = np.arange(P)
    width = 0.8 / (2 * len(names))
    for i, c in enumerate(names):
        axes[0, 1].bar(x + (2 * i) * width - 0.4, [r["clauses_real"].get(c, 0) for r in targets], width,
                       label=f"real: {c}", alpha=0.6)
        axes[0, 1].bar(x + (2 * i + 1) * width - 0.4, [r["clauses_gen"].get(c, 0) for r in targets], width,
                       label=f"gen: {c}")
    axes[0, 1].set_xlabel("target")
    axes[0, 1].set_ylabel("ended rollouts with the clause true")
    axes[0, 1].legend(fontsize=7)
    position = np.sum([r["terminal_position_hist"] for r in targets], axis=0)
    axes[1, 0].bar(np.arange(position.size), position)
    axes[1, 0].set_xlabel("chunk position of the terminating row (0 = initial state)")
    onset = np.sum([r["terminal_onset_hist"] for r in targets], axis=0)
    axes[1, 1].bar(np.arange(onset.size), onset)
    axes[1, 1].invert_xaxis()
    axes[1, 1].set_xlabel("denoising step t from which the terminating row stayed unhealthy")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
    fig.suptitle(f"{summary['task']}: termination of generated vs real rollouts", fontsize=11)
    _save(fig, out / "termination.png", plt)


def _save(fig, path, plt) -> None:
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def markdown(summary) -> str:
    """summary.md: the per-target table and the per-step guidance / clip table (every 1/8 of the steps)."""
    s = summary["settings"]
    g = s["guidance"]
    lines = [f"# Diagnosis of STITCH-OPE rollouts: {summary['task']}", "",
             f"{len(summary['targets'])} targets, {s['n_samples']} generated and {s['n_real']} real rollouts each, "
             f"T_gen {s['T_gen']}, γ {s['gamma']}; denoiser T = {s['denoiser']['horizon']}, D = "
             f"{s['denoiser']['n_diffusion_steps']}; guidance " + ", ".join(f"{k}={v}" for k, v in g.items())
             + f"; run seed {s['config']['seed']} (trial 0 of its estimate key). Behavior value "
             f"{summary['behavior_value']:.2f}.", "",
             "| target | oracle | generated ± SE | real ± SE | actions := mean action | replay error real / generated "
             "| len gen / real | |a−μπ(s)| gen / real | log π gen / real | final |a|≥1 | rows out of data range | "
             "mean guidance/denoiser | zero score |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary["targets"]:
        lines.append(
            f"| {r['target']} | {r['oracle']:.2f} | {r['estimate']:.2f} ± {r['estimate_se']:.2f} | "
            f"{r['real_value']:.2f} ± {r['real_value_se']:.2f} | {r['mean_action_value']:.2f} | "
            f"{r['replay_error']:.3f} / {r['self_consistency_error']:.3f} | {r['length_gen_mean']:.1f} / "
            f"{r['length_real_mean']:.1f} | {r['action_gap_gen']:.3f} / {r['action_gap_real']:.3f} | "
            f"{r['logp_gen']:.2f} / {r['logp_real']:.2f} | {r['final_actions_beyond_clip']:.3f} | "
            f"{r['rows_outside_data_range']:.3f} | {r['guidance_over_denoiser']:.3f} | {r['zero_score_mean']:.3f} |")
    if summary["targets"][0]["transition_error"] is not None:
        lines += ["", "Transition error of the generated rollouts against the real environment (mean |s_{t+1} − "
                  "step(s_t, a_t)| / data std over alive transitions), per target: " + ", ".join(
                      f"{r['target']}: {r['transition_error']:.3f}" for r in summary["targets"]) + "."]
    lines += ["", "Replay error: mean |ŝ − s| / data std over rows 1..T−1 when the denoiser, conditioned on a window's "
              "first state, is given the window's actions (inpainted at every step): windows of the target's real "
              "rollouts / of its generated rollouts (how far the generated states are from those the denoiser "
              f"itself makes for the generated actions). Behavior's real rollouts: "
              f"{summary['replay_error_behavior']:.3f}."]
    if summary["terminates"]:
        lines += ["", "Termination clauses at the terminating state (counts over rollouts, generated / real):", "",
                  "| target | " + " | ".join(summary["clauses"]) + " |", "|---|" + "---|" * len(summary["clauses"])]
        for r in summary["targets"]:
            lines.append(f"| {r['target']} | " + " | ".join(
                f"{r['clauses_gen'].get(c, 0)} / {r['clauses_real'].get(c, 0)}" for c in summary["clauses"]) + " |")
    per = summary["per_step"]
    D = len(per["t"])
    picks = sorted(set(np.linspace(0, D - 1, min(D, 9)).round().astype(int)))
    best = int(np.argmax([r["oracle"] for r in summary["targets"]]))
    lines += ["", f"Per denoising step, best target ({best}): action-row norms (raw units), fraction of actions "
              "|a| ≥ 1 before guidance, mean |target score| beyond / inside the clip, fraction of zero scores:", "",
              "| t | denoiser | guidance | noise | beyond clip | score beyond | score inside | zero score |",
              "|---|---|---|---|---|---|---|---|"]

    def cell(x):
        return "–" if x is None else f"{x:.4g}"

    for k in picks:
        lines.append(f"| {per['t'][k]} | " + " | ".join(cell(per[name][best][k]) for name in (
            "denoiser", "guidance", "noise", "beyond_clip", "score_beyond", "score_inside", "zero_score")) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- command line
def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True, help="suite (pendulum, hopper, walker2d, halfcheetah)")
    parser.add_argument("--config", help="eval config JSON (default experiments/configs/eval/<task>.json)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override an eval config key (repeatable), e.g. fit.stitch.n_samples=16")
    parser.add_argument("--denoiser", help="trained denoiser run directory (replaces fit.stitch.diffusion)")
    parser.add_argument("--work-dir", help="where a denoiser trained here goes (default runs/diagnose/<task>/stitch)")
    parser.add_argument("--n-real", type=int, help="real rollouts per target (default: n_samples)")
    parser.add_argument("--out", help="output directory (default experiments/results/diagnosis/<task>)")
    parser.add_argument("--no-progress", action="store_true")
    return parser.parse_args(argv)


def config_from_args(args) -> dict:
    from stitch_jax.cli import parse_assignment

    path = args.config or paths.EVAL_CONFIGS / f"{args.task}.json"
    config = runner.load_config(paths.resolve(path))
    if config["task"] != args.task:
        raise SystemExit(f"{path} is the eval config of task {config['task']!r}, not --task {args.task!r}")
    for text in args.overrides:
        config = runner.apply_override(config, *parse_assignment(text))
    if args.denoiser:
        config["fit"]["stitch"] = {k: v for k, v in config["fit"]["stitch"].items() if k != "diffusion_overrides"}
        config["fit"]["stitch"]["diffusion"] = args.denoiser
    return config


def main(argv=None) -> None:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    config = config_from_args(args)
    out = args.out or f"experiments/results/diagnosis/{args.task}"
    work_dir = args.work_dir or f"runs/diagnose/{args.task}/stitch"
    diagnose(config, out, work_dir=work_dir, n_real=args.n_real, progress=not args.no_progress)
    print((pathlib.Path(out) / "summary.md").read_text())


if __name__ == "__main__":
    main()
