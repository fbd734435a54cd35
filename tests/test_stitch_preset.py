"""The "original" preset of StitchOPE: known answers transcribed from the original STITCH-OPE code.

The transcriptions below are NumPy re-derivations of what the original PyTorch code computes (repository
`STITCH-OPE/stitch-ope`): `default_sample_fn`, `gradlog` and `p_sample_loop` of
`opelab/core/baselines/diffusion/diffusion.py` with the buffers of its `GaussianDiffusion`, the return loop of
`Diffuser.evaluate` (`opelab/core/baselines/diffuser.py`), and its termination tests
(`opelab/examples/d4rl/main_full.py`). Our side runs the library code with the preset's settings.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from stitch_jax import runner
from stitch_jax.data.normalize import Normalizer
from stitch_jax.data.transitions import Transitions
from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.sampler import SamplerConfig, sample_chunk_from_noise
from stitch_jax.diffusion.schedule import cosine_schedule
from stitch_jax.diffusion.stitching import discounted_returns
from stitch_jax.diffusion.train import TrainedDiffusion, make_model
from stitch_jax.envs.mjx_tasks import (MJX_TASKS, halfcheetah_is_terminal, hopper_is_terminal,
                                       hopper_reference_is_terminal, walker2d_is_terminal,
                                       walker2d_reference_is_terminal)
from stitch_jax.envs.registry import make_task, reference_is_terminal
from stitch_jax.estimators.stitch import StitchOPE
from stitch_jax.estimators.stitch_preset import ORIGINAL, PRESETS, get_preset
from stitch_jax.policies.gaussian import GaussianPolicy
from stitch_jax.policies.scores import score
from stitch_jax.reward import RewardModel, TrueReward

S, A, T, D, N = 3, 2, 4, 6, 5
NORM = Normalizer(mean=jnp.array([0.5, -1.0, 2.0, 0.1, -0.2]), std=jnp.array([2.0, 0.5, 3.0, 1.5, 2.5]))
CONFIG = DiffusionConfig(horizon=T, n_diffusion_steps=D, dim=8, dim_mults=(1,), steps=1, windows="reference")


def unet_diffusion(config, obs_dim, act_dim, normalizer):
    """A TrainedDiffusion of `config` with zero U-Net parameters: in these tests its program is traced or its
    config read, never run."""
    model = make_model(config, obs_dim + act_dim)
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), jnp.zeros((1, config.horizon, obs_dim + act_dim)),
                            jnp.zeros((1,), jnp.int32))
    params = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    return TrainedDiffusion(config=config, obs_dim=obs_dim, act_dim=act_dim, params=params,
                            schedule=cosine_schedule(config.n_diffusion_steps), normalizer=normalizer)


@dataclasses.dataclass(frozen=True)
class MixingDenoiser:
    """A fixed smooth ε̂(x, t): the optimal denoiser of independent N(mu0, s0²) entries, b (x − a mu0) / (a² s0² + b²)
    with a = √ᾱ_t, b = √(1 − ᾱ_t) (so x̂₀ stays of the data's size), plus a term that mixes the columns, the rows
    and the step, 0.1 tanh(x W + (t + 1) c / D) + 0.05 x[:, ::-1] V."""

    def apply(self, params, x, t):
        abar = params["abar"][t][:, None, None]
        a, b = jnp.sqrt(abar), jnp.sqrt(1.0 - abar)
        step = (jnp.asarray(t, jnp.float32)[:, None, None] + 1.0) / D
        return (b * (x - a * params["mu0"]) / (a**2 * params["s0"] ** 2 + b**2)
                + 0.1 * jnp.tanh(x @ params["w"] + step * params["c"]) + 0.05 * x[:, ::-1] @ params["v"])


def mixing_eps(params, x, t):
    """`MixingDenoiser.apply` in NumPy (float64) at the integer step t."""
    p = {k: np.asarray(v, np.float64) for k, v in params.items()}
    a, b = np.sqrt(p["abar"][t]), np.sqrt(1.0 - p["abar"][t])
    return (b * (x - a * p["mu0"]) / (a**2 * p["s0"] ** 2 + b**2)
            + 0.1 * np.tanh(x @ p["w"] + (t + 1.0) / D * p["c"]) + 0.05 * x[:, ::-1] @ p["v"])


@struct.dataclass
class MixingDiffusion:
    """A TrainedDiffusion's fields with `MixingDenoiser` as the model."""

    params: dict
    schedule: object
    normalizer: Normalizer
    config: DiffusionConfig = struct.field(pytree_node=False)
    obs_dim: int = struct.field(pytree_node=False)
    act_dim: int = struct.field(pytree_node=False)

    @property
    def model(self):
        return MixingDenoiser()


def mixing_diffusion():
    k = jax.random.split(jax.random.PRNGKey(0), 5)
    schedule = cosine_schedule(D)
    params = {"abar": schedule.alphas_cumprod, "mu0": 0.5 * jax.random.normal(k[0], (S + A,)),
              "s0": jax.random.uniform(k[1], (S + A,), minval=0.5, maxval=1.2),
              "w": jax.random.normal(k[2], (S + A, S + A)), "c": jax.random.normal(k[3], (S + A,)),
              "v": jax.random.normal(k[4], (S + A, S + A))}
    return MixingDiffusion(params=params, schedule=schedule, normalizer=NORM, config=CONFIG, obs_dim=S, act_dim=A)


POLICY = GaussianPolicy(S, A, hidden=(4,))
TARGET = POLICY.init(jax.random.PRNGKey(2))
BEHAVIOR = POLICY.init(jax.random.PRNGKey(3))


# ------------------------------------------------------------------ the original's guided sampling, in NumPy
def original_buffers(n_timesteps):
    """`cosine_beta_schedule` and the `GaussianDiffusion` buffers, float32 as the original's torch tensors."""
    steps = n_timesteps + 1
    x = np.linspace(0, steps, steps)
    abar = np.cos(((x / steps) + 0.008) / (1 + 0.008) * np.pi * 0.5) ** 2
    abar = abar / abar[0]
    betas = np.clip(1 - abar[1:] / abar[:-1], 0, 0.999).astype(np.float32)
    alphas = (1 - betas).astype(np.float32)
    ac = np.cumprod(alphas, dtype=np.float32)
    ac_prev = np.concatenate([np.ones(1, np.float32), ac[:-1]])
    post_var = betas * (1 - ac_prev) / (1 - ac)
    return dict(sqrt_recip=np.sqrt(1 / ac), sqrt_recipm1=np.sqrt(1 / ac - 1),
                log_var=np.log(np.maximum(post_var, 1e-20)),
                coef1=betas * np.sqrt(ac_prev) / (1 - ac), coef2=(1 - ac_prev) * np.sqrt(alphas) / (1 - ac))


def mlp_mean(params, s):
    """The policy's pre-squash mean μ(s) of a one-hidden-layer ReLU MLP, in NumPy."""
    p = jax.tree_util.tree_map(np.asarray, params)
    h = np.maximum(s @ p["hidden_0"]["kernel"] + p["hidden_0"]["bias"], 0.0)
    return h @ p["mean"]["kernel"] + p["mean"]["bias"]


def gradlog(params, m, normalize):
    """∇ₐ Σ log N(a; tanh μ(s), 1) at the rows of m, zero in the state columns; unit rows when `normalize`."""
    g = np.tanh(mlp_mean(params, m[..., :S])) - m[..., S:]
    if normalize:
        g = g / (np.linalg.norm(g, axis=-1, keepdims=True) + 1e-6)
    out = np.zeros_like(m)
    out[..., S:] = g
    return out


def original_step(eps, x, t, hp, cond, buffers, noise):
    """`default_sample_fn` (no adaptive factor): x [n, T, S+A] normalised -> x of step t − 1 (before the loop's
    conditioning)."""
    mean, std = np.asarray(NORM.mean, np.float64), np.asarray(NORM.std, np.float64)
    x_recon = buffers["sqrt_recip"][t] * x - buffers["sqrt_recipm1"][t] * eps(x, t)
    model_mean = buffers["coef1"][t] * x_recon + buffers["coef2"][t] * x
    model_std = np.exp(0.5 * buffers["log_var"][t])
    normalize_v = not hp["clamp"] and hp["normalize_grad"]
    m = model_mean * std + mean
    for _ in range(hp["k_guide"]):
        gradient = gradlog(TARGET, m, normalize_v)
        neg_grad = gradlog(BEHAVIOR, m, normalize_v)
        if hp["normalize_grad"]:
            if hp["clamp"]:
                gradient = np.clip(gradient, -hp["l_inf"], hp["l_inf"])
                neg_grad = np.clip(hp["ratio"] * neg_grad, -hp["l_inf"], hp["l_inf"])
            else:
                neg_grad = hp["ratio"] * neg_grad
        m = m + hp["action_scale"] * (gradient - neg_grad)
        m = (m - mean) / std
        m[:, 0, :S] = cond
        m = m * std + mean
    model_mean = (m - mean) / std
    return model_mean + model_std * (noise if t > 0 else 0.0)


def original_chunk(diffusion, cond_raw, noise, hp):
    """`p_sample_loop` with its noise given: raw windows [n, T, S+A]."""
    buffers = {k: v.astype(np.float64) for k, v in original_buffers(D).items()}
    cond = (cond_raw - np.asarray(NORM.mean[:S], np.float64)) / np.asarray(NORM.std[:S], np.float64)
    x = np.array(noise[0], np.float64)
    x[:, 0, :S] = cond
    for i, t in enumerate(range(D - 1, -1, -1)):
        x = original_step(lambda x, t: mixing_eps(diffusion.params, x, t), x, t, hp, cond, buffers,
                          np.asarray(noise[i + 1], np.float64))
        x[:, 0, :S] = cond
    return x * np.asarray(NORM.std, np.float64) + np.asarray(NORM.mean, np.float64)


def _target_score(obs, act):
    return score(POLICY, TARGET, obs, act, mode=ORIGINAL.keywords["score_mode"])


def _behavior_score(obs, act):
    return score(POLICY, BEHAVIOR, obs, act, mode=ORIGINAL.keywords["behavior_score_mode"])


@jax.jit
def _sample(diffusion, cond, noise, guidance, sampler):
    return sample_chunk_from_noise(diffusion, cond, noise, _target_score, _behavior_score, guidance, sampler=sampler)


def ours(diffusion, cond_raw, noise, guidance, sampler):
    return np.asarray(_sample(diffusion, jnp.asarray(cond_raw, jnp.float32), noise, guidance, sampler), np.float64)


@pytest.mark.parametrize("guidance", [GuidanceConfig.d4rl(),
                                      GuidanceConfig.acrobot(ratio=0.7, action_scale=0.3, k_guide=2)],
                         ids=["d4rl-clamp", "unit-rows-twice"])
def test_guided_chunk_matches_the_original_default_sample_fn(guidance):
    """The preset's guided DDPM chunk equals the NumPy transcription of the original to float32 rounding, with a
    fixed denoiser and fixed noise (D = 6 steps, the last one t = 0 without noise); with the first row's score
    at the conditioning state (our default) or without the behavior term it does not."""
    diffusion = mixing_diffusion()
    guidance = ORIGINAL.apply("guidance", guidance)
    sampler = ORIGINAL.apply("sampler", SamplerConfig())
    assert not guidance.condition_first and not sampler.clip_denoised
    cond_raw = np.asarray(jax.random.normal(jax.random.PRNGKey(4), (N, S)) * 2.0, np.float64)
    noise = jax.random.normal(jax.random.PRNGKey(5), (D + 1, N, T, S + A))
    hp = dict(action_scale=guidance.action_scale, ratio=guidance.ratio, normalize_grad=guidance.normalize_grad,
              clamp=guidance.clamp, l_inf=guidance.l_inf, k_guide=guidance.k_guide)
    expected = original_chunk(diffusion, cond_raw, noise, hp)
    got = ours(diffusion, cond_raw, noise, guidance, sampler)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(got[:, 0, :S], cond_raw.astype(np.float32))
    # the test can tell the settings apart: the first row's action moves with condition_first, all rows without
    # the behavior term, and the clamp fires on some entries and not on others
    first = ours(diffusion, cond_raw, noise, guidance.replace(condition_first=True), sampler)
    assert np.abs(first[:, 0, S:] - expected[:, 0, S:]).max() > 1e-3
    no_negative = ORIGINAL.apply("guidance", dataclasses.replace(guidance, ratio=0.0))
    assert np.abs(ours(diffusion, cond_raw, noise, no_negative, sampler) - expected).max() > 1e-3
    if guidance.clamp:
        g = gradlog(TARGET, expected, False)[..., S:]
        assert (np.abs(g) > 1).mean() > 0.1 and (np.abs(g) < 1).mean() > 0.1
    assert np.abs(expected).max() < 20  # windows of the data's size


def test_matmul_precision_highest_sets_every_product_of_the_chunk_to_full_float32():
    """On a CPU the numbers are the same, so the property checked is the program: with "highest" every
    dot_general and convolution of the traced chunk (denoiser and scores) carries precision HIGHEST, by default
    none does."""
    diffusion = unet_diffusion(CONFIG, S, A, NORM)
    cond = jnp.zeros((2, S))
    noise = jnp.zeros((D + 1, 2, T, S + A))

    def program(sampler):
        return str(jax.make_jaxpr(lambda c, z: sample_chunk_from_noise(
            diffusion, c, z, lambda o, a: score(POLICY, TARGET, o, a, mode="reference"),
            lambda o, a: score(POLICY, BEHAVIOR, o, a, mode="reference"), GuidanceConfig.d4rl(),
            sampler=sampler))(cond, noise))

    highest, default = program(SamplerConfig(matmul_precision="highest")), program(SamplerConfig())
    products = highest.count("dot_general[") + highest.count("conv_general_dilated[")
    assert products > 5 and highest.count("precision=(Precision.HIGHEST, Precision.HIGHEST)") == products
    assert "Precision.HIGHEST" not in default
    assert ORIGINAL.apply("sampler", SamplerConfig()).matmul_precision == "highest"
    with pytest.raises(ValueError, match="matmul_precision must be one of"):
        SamplerConfig(matmul_precision="tf32")
    with pytest.raises(ValueError, match="contradicts matmul_dtype='bfloat16'"):
        SamplerConfig(matmul_precision="highest", matmul_dtype="bfloat16")


# ------------------------------------------------------------------ training windows
def flagged_transitions(lengths, flags):
    """Episodes of the given lengths, `flags[i]` "terminal", "timeout" or None (an unflagged tail)."""
    n = sum(lengths)
    terminals, timeouts = np.zeros(n, bool), np.zeros(n, bool)
    for end, flag in zip(np.cumsum(lengths), flags):
        if flag == "terminal":
            terminals[end - 1] = True
        elif flag == "timeout":
            timeouts[end - 1] = True
    obs = np.arange(2 * n, dtype=np.float32).reshape(n, 2)
    return Transitions(obs, np.zeros((n, 1)), np.zeros(n), obs, terminals, timeouts)


def original_window_starts(transitions, T, stride):
    """`extract_valid_trajectories_v2`'s scan, row by row."""
    flags = transitions.terminals | transitions.timeouts
    starts, i = [], 0
    while i < len(flags) - T:
        if flags[i:i + T].any():
            i += 1
            continue
        starts.append(i)
        i += stride
    return starts


@pytest.mark.parametrize("lengths, flags, T, stride, expected", [
    ([4, 2, 5, 3], ["terminal", "timeout", "terminal", None], 3, 1, [0, 6, 7]),
    ([4, 2, 5, 3], ["terminal", "timeout", "terminal", None], 3, 2, [0, 6]),
    ([3, 6], ["timeout", None], 1, 4, [0, 4]),  # the scan steps over the second episode's start (row 3)
    ([9, 7, 12, 5], ["timeout", "terminal", "timeout", "timeout"], 2, 3, [0, 3, 6, 9, 12, 16, 19, 22, 25, 28]),
])
def test_reference_windows_drop_every_window_holding_a_flag(lengths, flags, T, stride, expected):
    from stitch_jax.data.windows import reference_window_starts, training_window_starts, window_starts

    data = flagged_transitions(lengths, flags)
    starts = reference_window_starts(data, T, stride)
    assert starts.dtype == np.int32
    np.testing.assert_array_equal(starts, expected)
    np.testing.assert_array_equal(starts, original_window_starts(data, T, stride))
    np.testing.assert_array_equal(training_window_starts(data, T, stride, rule="reference"), expected)
    np.testing.assert_array_equal(training_window_starts(data, T, stride), window_starts(data, T, stride))
    assert len(window_starts(data, T, stride)) > len(expected)  # the default keeps windows ending on a flag


def test_the_window_rule_is_a_diffusion_config_field_that_training_uses():
    from stitch_jax.diffusion.train import train_diffusion

    data = flagged_transitions([4, 4, 4], ["timeout", "terminal", "timeout"])  # every window of 4 holds a flag
    with pytest.raises(ValueError, match="no window of T=4 rows without a terminal or timeout flag"):
        train_diffusion(CONFIG.replace(windows="reference"), data, jax.random.PRNGKey(0), progress=False)
    assert DiffusionConfig().windows == "episode"
    assert DiffusionConfig.from_dict(CONFIG.to_dict()).windows == "reference"
    with pytest.raises(ValueError, match="windows must be one of"):
        DiffusionConfig(windows="inside")


# ------------------------------------------------------------------ returns, termination
def original_returns(rewards, end, gamma):
    """`Diffuser.evaluate`'s loop: Σ_{t < end − 1} γᵗ r_t for each rollout."""
    out = []
    for r, e in zip(rewards, end):
        total, g = 0.0, 1.0
        for t in range(e - 1):
            total += r[t] * g
            g *= gamma
        out.append(total)
    return np.asarray(out)


def test_reference_returns_are_the_original_sum():
    T_gen, gamma = 9, 0.9
    end = np.array([0, 1, 2, 5, 8, 9])  # end index = first terminated row (T_gen: never terminated)
    alive = np.arange(T_gen)[None, :] < end[:, None]
    rewards = np.asarray(jax.random.normal(jax.random.PRNGKey(0), (len(end), T_gen)))
    got = discounted_returns(jnp.asarray(rewards), jnp.asarray(alive), gamma, reference=True)
    np.testing.assert_allclose(got, original_returns(rewards, end, gamma), rtol=1e-6, atol=1e-6)
    full = discounted_returns(jnp.asarray(rewards), jnp.asarray(alive), gamma)
    assert np.abs(np.asarray(full) - original_returns(rewards, end, gamma))[2:].min() > 1e-3
    assert ORIGINAL.keywords["returns"] == "reference"


def test_reference_termination_adds_the_original_clauses():
    hopper = np.full(11, 0.05, np.float32)
    hopper[0] = 1.2
    assert not hopper_reference_is_terminal(hopper) and not hopper_is_terminal(hopper)
    big = hopper.copy()
    big[2] = 100.0  # |s[2]| = 100: terminated by the original's |s[2:]| < 100, not by ours
    assert hopper_reference_is_terminal(big) and not hopper_is_terminal(big)
    below = hopper.copy()
    below[5] = -99.9
    assert not hopper_reference_is_terminal(below)
    walker = np.full(17, 0.05, np.float32)
    walker[0] = 1.2
    nan = walker.copy()
    nan[7] = np.nan  # the original tests every entry for finiteness, ours the height and angle only
    assert walker2d_reference_is_terminal(nan) and not walker2d_is_terminal(nan)
    assert not walker2d_reference_is_terminal(walker)
    assert reference_is_terminal("hopper") is hopper_reference_is_terminal
    assert reference_is_terminal("walker2d") is walker2d_reference_is_terminal
    assert reference_is_terminal("halfcheetah") is halfcheetah_is_terminal is MJX_TASKS["halfcheetah"].is_terminal
    assert reference_is_terminal("pendulum") is make_task("pendulum").is_terminal
    with pytest.raises(ValueError, match="no reference termination for task 'nosuch'"):
        reference_is_terminal("nosuch")


def hopper_like_task():
    """A stand-in TaskSpec named hopper (11 / 3 dims, no brax), enough for StitchOPE's construction."""
    return dataclasses.replace(make_task("pendulum"), name="hopper", obs_dim=11, act_dim=3, horizon=16)


def test_stitch_termination_switch_selects_the_original_predicate():
    diffusion = unet_diffusion(DiffusionConfig(horizon=4, n_diffusion_steps=4, dim=8, dim_mults=(1,)), 11, 3,
                               Normalizer(jnp.zeros(14), jnp.ones(14)))
    policy = GaussianPolicy(11, 3, hidden=(4,))
    task = hopper_like_task()
    reward = TrueReward(lambda o, a: jnp.ones(o.shape[:-1]))
    common = dict(behavior=(policy, policy.init(jax.random.PRNGKey(1))), task=task, n_samples=2)
    state = np.full(11, 0.05, np.float32)
    state[0], state[2] = 1.2, 100.0
    default = StitchOPE(diffusion, reward, policy, **common)
    reference = StitchOPE(diffusion, reward, policy, termination="reference", **common)
    assert default.termination == "task" and not default.is_terminal(state)
    assert reference.is_terminal is hopper_reference_is_terminal and reference.is_terminal(state)
    with pytest.raises(ValueError, match="needs a task and no is_terminal"):
        StitchOPE(diffusion, reward, policy, termination="reference", is_terminal=hopper_is_terminal, **common)
    with pytest.raises(ValueError, match="termination must be one of"):
        StitchOPE(diffusion, reward, policy, termination="brax", **common)


# ------------------------------------------------------------------ the reward model
def test_reference_reward_model_is_one_raw_input_mlp_trained_1000_steps():
    """One 64-64 MLP, its input the raw concat(s, a) (identity normalizer and reward scale), 1000 Adam steps by
    default, and only rows of flagged episodes: the unflagged tail's reward of 1e4 never enters a batch."""
    _, flagged = pendulum_data()  # 300 rows in episodes of 50 (the shapes of the fit test below: one compile)
    tail = 100
    obs = np.concatenate([flagged.observations * 10.0, np.full((tail, 3), 5.0, np.float32)])
    act = np.concatenate([flagged.actions, np.zeros((tail, 1), np.float32)])
    rewards = np.concatenate([0.1 * obs[:300, 0], np.full(tail, 1e4)])
    timeouts = np.concatenate([flagged.timeouts, np.zeros(tail, bool)])
    data = Transitions(obs, act, rewards, obs, np.zeros(len(obs), bool), timeouts)
    model, losses = RewardModel.fit_reference_with_history(data, jax.random.PRNGKey(2))
    assert losses.shape == (1000,) and losses[-50:].mean() < 0.2 * losses[:50].mean()
    assert losses.max() < 1e5  # a batch holding a tail row would have a mean squared error near 1e8 / 32
    shapes = jax.tree_util.tree_map(lambda x: x.shape, model.params)["params"]
    assert shapes == {"Dense_0": {"kernel": (1, 4, 64), "bias": (1, 64)},
                      "Dense_1": {"kernel": (1, 64, 64), "bias": (1, 64)},
                      "Dense_2": {"kernel": (1, 64, 1), "bias": (1, 1)}}
    assert model.n_members == 1 and model.hidden == (64, 64)
    np.testing.assert_array_equal(model.normalizer.mean, 0.0)
    np.testing.assert_array_equal(model.normalizer.std, 1.0)
    layer = {name: jax.tree_util.tree_map(lambda x: np.asarray(x[0], np.float64), p)
             for name, p in model.params["params"].items()}
    h = np.concatenate([obs[:7], act[:7]], -1).astype(np.float64)
    for name in ("Dense_0", "Dense_1"):
        h = np.maximum(h @ layer[name]["kernel"] + layer[name]["bias"], 0.0)
    by_hand = h @ layer["Dense_2"]["kernel"] + layer["Dense_2"]["bias"]
    np.testing.assert_allclose(model.predict(obs[:7], act[:7]), by_hand[:, 0], rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match="no transition has a terminal or timeout flag"):
        RewardModel.fit_reference(Transitions(obs, act, rewards, obs, np.zeros(len(obs), bool),
                                              np.zeros(len(obs), bool)), jax.random.PRNGKey(0))


# ------------------------------------------------------------------ the preset as a whole
def pendulum_data(n=300):
    """The pendulum task and `n` transitions of its dims in episodes of 50 (values of no consequence here)."""
    rng = np.random.default_rng(7)
    obs, act = rng.normal(size=(n, 3)), rng.uniform(-1, 1, size=(n, 1))
    timeouts = np.arange(n) % 50 == 49
    return make_task("pendulum"), Transitions(obs, act, -np.abs(obs[:, 0]), obs, np.zeros(n, bool), timeouts)


def pendulum_denoiser(windows):
    return unet_diffusion(DiffusionConfig(horizon=4, n_diffusion_steps=4, dim=8, dim_mults=(1,), windows=windows), 3,
                          1, Normalizer(jnp.zeros(4), jnp.ones(4)))


def test_preset_is_plain_data_with_every_switch():
    assert PRESETS["original"] is ORIGINAL is get_preset("original") is get_preset(ORIGINAL)
    assert ORIGINAL.to_dict() == {
        "name": "original",
        "keywords": {"score_mode": "reference", "behavior_score_mode": "reference", "termination": "reference",
                     "returns": "reference", "reward": "reference"},
        "guidance": {"condition_first": False},
        "sampler": {"clip_denoised": False, "clip_actions": False, "matmul_precision": "highest"},
        "diffusion": {"windows": "reference"}}
    json.dumps(ORIGINAL.to_dict())
    with pytest.raises(ValueError, match="unknown StitchOPE preset 'paper'; known: original"):
        get_preset("paper")


def test_fit_with_the_preset_sets_every_switch_and_conflicts_are_errors():
    task, data = pendulum_data()
    policy = GaussianPolicy(3, 1, hidden=(4,))
    common = dict(behavior=(policy, policy.init(jax.random.PRNGKey(1))), task=task, n_samples=2, progress=False)
    est = StitchOPE.fit(data, policy, jax.random.PRNGKey(0), diffusion=pendulum_denoiser("reference"),
                        preset="original", guidance=GuidanceConfig.pendulum(), **common)
    assert (est.score_mode, est.behavior_score_mode, est.termination, est.returns) == ("reference",) * 4
    assert not est.guidance.condition_first and est.guidance.action_scale == 0.1  # the given numbers stay
    assert not est.sampler.clip_denoised and est.sampler.matmul_precision == "highest"
    assert isinstance(est.reward, RewardModel) and est.reward.n_members == 1
    assert est.is_terminal is reference_is_terminal("pendulum")

    def fit(**kwargs):
        return StitchOPE.fit(data, policy, jax.random.PRNGKey(0), preset="original",
                             **{"diffusion": pendulum_denoiser("reference"), **common, **kwargs})

    with pytest.raises(ValueError, match=r"preset 'original' sets score_mode='reference', but "
                                         r"score_mode='autodiff' was given"):
        fit(score_mode="autodiff")
    with pytest.raises(ValueError, match="sets reward='reference', but reward='true'"):
        fit(reward="true")
    with pytest.raises(ValueError, match=r"sets SamplerConfig.clip_denoised=False, but clip_denoised=True"):
        fit(sampler=SamplerConfig(clip_denoised=True))
    with pytest.raises(ValueError, match="needs a denoiser trained with windows='reference'; the one given was "
                                         "trained with windows='episode'"):
        fit(diffusion=pendulum_denoiser("episode"))
    assert ORIGINAL.apply("diffusion", DiffusionConfig()).windows == "reference"


def test_the_eval_config_key_reaches_the_fit_and_the_denoiser_trained_by_the_runner(tmp_path, monkeypatch):
    """`fit.stitch.preset` (set by --set) stays a fit keyword; a denoiser the runner trains from a config path gets
    the preset's window rule; JSON that names a conflicting field is an error."""
    import stitch_jax.diffusion.train as train

    config = runner.apply_override({**runner.DEFAULTS, "task": "pendulum", "estimators": ["stitch"]},
                                   "fit.stitch.preset", "original")
    assert config["fit"]["stitch"] == {"preset": "original"}
    config_file = tmp_path / "denoiser.json"
    raw = {"task": "pendulum", **CONFIG.to_dict()}
    del raw["windows"]  # a config file written before the switch existed
    config_file.write_text(json.dumps(raw))
    trained = []
    monkeypatch.setattr(train, "train_diffusion", lambda cfg, *a, **k: trained.append(cfg) or "trained")
    settings = {**config["fit"]["stitch"], "diffusion": str(config_file), "diffusion_overrides": {"steps": 2},
                "guidance": {"action_scale": 0.2}, "sampler": {"method": "ddpm"}}
    kwargs, _ = runner.fit_keywords("stitch", settings, None, 0, tmp_path / "stitch", False)
    assert kwargs["preset"] == "original" and kwargs["diffusion"] == "trained"
    assert trained[0].windows == "reference" and trained[0].steps == 2
    assert kwargs["guidance"].action_scale == 0.2 and kwargs["sampler"] == SamplerConfig()
    kwargs, _ = runner.fit_keywords("stitch", {"diffusion": str(config_file)}, None, 0, tmp_path / "plain", False)
    assert trained[1].windows == "episode" and "preset" not in kwargs
    hopper = runner.load_config("eval/hopper_original.json")["fit"]["stitch"]
    kwargs, _ = runner.fit_keywords("stitch", hopper, None, 0, tmp_path / "hopper", False)
    assert kwargs["preset"] == "original" and trained[2].windows == "reference" and trained[2].steps == 60000
    assert kwargs["guidance"] == GuidanceConfig.d4rl() and "sampler" not in kwargs and "reward" not in kwargs
    for bad, match in [({"sampler": {"clip_denoised": True}}, r"fit.stitch.sampler.clip_denoised=False"),
                       ({"sampler": {"clip_actions": True}}, r"fit.stitch.sampler.clip_actions=False"),
                       ({"guidance": {"condition_first": True}}, r"fit.stitch.guidance.condition_first=False"),
                       ({"diffusion_overrides": {"windows": "episode"}}, r"denoiser.json \(with diffusion_overrides"
                                                                         r"\): windows='reference'")]:
        with pytest.raises(ValueError, match=match):
            runner.fit_keywords("stitch", {**settings, **bad}, None, 0, tmp_path / "bad", False)
