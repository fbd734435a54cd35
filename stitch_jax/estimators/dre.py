"""Kernel density-ratio estimation (black-box, Mousavi et al. style; spec §6, "DRE"), made finite-horizon.

Choice: time-indexed ratios. The reference learns one stationary ratio w(s, a) with a loss in which γ does not
enter and reports the average-reward value (Σ r w / Σ w)/(1 − γ) (an infinite-horizon quantity, spec §10.11).
Here a weight network w(s, a, t/H) ≥ 0 (softplus output) estimates, for every t < H, the ratio
w_t = d_t^π / d^D between the distribution of (s_t, a_t) under π (alive, so its mass is the survival
probability) and the pooled logged (s, a) distribution. These ratios are characterised by the finite-horizon
flow equations, written with kernel mean embeddings (a' ~ π(s'), d the true terminal flag):

    d_0^π   = μ_0 × π                  ⇔  E_D[w_0(x) k(x, ·)] = E_{s0~μ0, a0~π}[k(x_0, ·)]
    d_{t+1}^π = P^π d_t^π               ⇔  E_D[w_{t+1}(x) k(x, ·)] = E_D[w_t(x) (1 − d) k(x', ·)]

and the loss is the squared MMD of each equation (unbiased U-statistic quadratic forms of kernel matrices on a
minibatch, i = j pairs dropped), averaged over the H equations with `n_times` random t per step. Weights are
not self-normalised: the initial-state equation pins their scale, and each flow term is divided by (E_D[w_t])²
so that it is invariant to a common rescaling of (w_t, w_{t+1}); without that the H − 1 flow residuals,
quadratic in the scale, shrink every weight towards 0. Survival mass (termination) is kept, as (1 − d) enters
the flow. The value is then the oracle's H-step quantity

    V̂ = Σ_{t<H} γᵗ E_D[w_t(x) r] = Γ_H · E_{t ~ γᵗ/Γ_H, x ~ D}[w_t(x) r],   Γ_H = Σ_{t<H} γᵗ,

estimated from `n_value` (t, transition) pairs drawn with the key (the per-sample values `[n_value]`). The
weights are the network's softplus outputs, not products of per-step policy ratios, so unlike PDIS and DR they
need no log space or truncation to stay finite over long horizons or on data that mixes several policies.

Kernel: k(x, y) = exp(−‖x − y‖₂ / bandwidth) on normalised x = (s, a) (the reference's Laplacian-type kernel on
the unsquared distance; the reference uses raw inputs with a per-env scale); bandwidth = the median pairwise
distance of 1024 logged rows unless given.

Hyperparameters (fit keywords): hidden (32, 32) leaky-ReLU, steps 3000, batch_size 128 (transitions and initial
states per step), n_times 2, learning_rate 3e-3 (Adam, cosine-decayed), bandwidth None (median heuristic),
n_value 4096. Training runs inside `sample_values` (one `lax.scan`), one weight net per (trial, policy).
Assumptions: target actions are sampled from π (no densities needed; no behavior policy needed); initial states
come from the task's reset distribution when a task is given, else the dataset's episode starts; the pooled logged
(s, a) distribution covers d_t^π; timeouts are not terminals.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from stitch_jax.data.normalize import Normalizer
from stitch_jax.estimators.base import BatchedEstimator, check_inputs, first_nonfinite, resolve_horizon_gamma
from stitch_jax.estimators.fqe import horizon_sum
from stitch_jax.estimators.logged import initial_state_sampler
from stitch_jax.estimators.mlp import mlp_apply, mlp_init

SOFTPLUS_INV_ONE = float(np.log(np.expm1(1.0)))  # softplus(SOFTPLUS_INV_ONE) = 1: weights start at 1


def laplace_kernel(x, y, bandwidth):
    """k(x_i, y_j) = exp(−‖x_i − y_j‖ / bandwidth) for x `[n, D]`, y `[m, D]` -> `[n, m]`."""
    sq = jnp.sum(x**2, -1)[:, None] + jnp.sum(y**2, -1)[None, :] - 2.0 * x @ y.T
    return jnp.exp(-jnp.sqrt(jnp.maximum(sq, 1e-12)) / bandwidth)


def median_distance(x, n: int = 1024) -> float:
    """Median pairwise distance among the first `n` rows spread evenly over `x [N, D]` (the bandwidth default)."""
    x = np.asarray(x, np.float64)[np.linspace(0, len(x) - 1, min(n, len(x))).astype(int)]
    d = np.sqrt(np.maximum(((x[:, None] - x[None]) ** 2).sum(-1), 0.0))
    median = float(np.median(d[np.triu_indices(len(x), 1)])) if len(x) > 1 else 1.0
    return max(median, 1e-6)


def _positive_int(value, name):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


class DRE(BatchedEstimator):
    """Time-indexed kernel density-ratio estimator (see the module doc)."""

    name = "dre"
    bad_what = "sample"

    def __init__(self, data: dict, target_policy, *, horizon: int, gamma: float, init_pool, init_sampler,
                 hidden=(32, 32), steps: int = 3000, batch_size: int = 128, n_times: int = 2,
                 learning_rate: float = 3e-3, n_value: int = 4096):
        self.data, self.target_policy, self.horizon, self.gamma = data, target_policy, int(horizon), float(gamma)
        self.init_pool, self.init_sampler = init_pool, init_sampler
        self.hidden = tuple(_positive_int(h, "hidden width") for h in hidden)
        self.steps, self.batch_size = _positive_int(steps, "steps"), _positive_int(batch_size, "batch_size")
        self.n_times, self.n_value = _positive_int(n_times, "n_times"), _positive_int(n_value, "n_value")
        if not learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {learning_rate!r}")
        self.learning_rate = float(learning_rate)

    @classmethod
    def fit(cls, transitions, target_policy, key, *, task=None, behavior=None, horizon=None, gamma=None,
            progress: bool = True, bandwidth: float | None = None, **hyperparameters) -> "DRE":
        """Prepare the normalised data and the kernel bandwidth; the weight nets train in `estimate`. `behavior`,
        `key` and `progress` are unused (DRE needs no behavior policy)."""
        check_inputs(transitions, target_policy, task)
        horizon, gamma = resolve_horizon_gamma(task, horizon, gamma)
        normalizer = Normalizer.for_transitions(transitions)
        x = normalizer.normalize(jnp.concatenate([transitions.observations, transitions.actions], -1))
        bandwidth = median_distance(x) if bandwidth is None else float(bandwidth)
        if not bandwidth > 0:
            raise ValueError(f"bandwidth must be > 0, got {bandwidth!r}")
        data = {"x": x, "next_obs": jnp.asarray(transitions.next_observations),
                "not_terminal": jnp.asarray(~transitions.terminals, jnp.float32),
                "rewards": jnp.asarray(transitions.rewards), "mean": normalizer.mean, "std": normalizer.std,
                "bandwidth": jnp.float32(bandwidth)}
        pool, sampler = initial_state_sampler(task, transitions)
        return cls(data, target_policy, horizon=horizon, gamma=gamma, init_pool=pool, init_sampler=sampler,
                   **hyperparameters)

    def model_tree(self):
        return self.data, self.init_pool

    def dynamic_args(self):
        return self.gamma

    def _normalize(self, data, obs, act):
        return (jnp.concatenate([obs, act], -1) - data["mean"]) / data["std"]

    def _weights(self, net, x, t):
        """w(x, t) for x `[B, D]` and times `t [n]` -> `[n, B]`."""
        inputs = jnp.concatenate([jnp.broadcast_to(x[None], (t.shape[0],) + x.shape),
                                  jnp.broadcast_to((t / self.horizon)[:, None, None], (t.shape[0], x.shape[0], 1))],
                                 -1)
        return jax.nn.softplus(mlp_apply(net, inputs, "leaky_relu")[..., 0])

    def _train(self, data, pool, params, key):
        D = data["x"].shape[1]
        n, B, H = data["x"].shape[0], self.batch_size, self.horizon
        k_init, k_train = jax.random.split(key)
        net = mlp_init(k_init, (D + 1,) + self.hidden + (1,), last_scale=0.1)
        net[-1]["bias"] = jnp.full_like(net[-1]["bias"], SOFTPLUS_INV_ONE)
        optimizer = optax.adam(optax.cosine_decay_schedule(self.learning_rate, self.steps))
        bw = data["bandwidth"]

        def loss_fn(net, x, x_next, alive, x0, t):
            off = 1.0 - jnp.eye(B)  # U-statistics: drop the i = j pairs (not independent draws)
            k_xx, k_nn = laplace_kernel(x, x, bw) * off, laplace_kernel(x_next, x_next, bw) * off
            k_nx = laplace_kernel(x_next, x, bw) * off
            w_t = self._weights(net, x, jnp.concatenate([jnp.zeros((1,)), t, t + 1.0])) / B
            w0, w_now, w_next = w_t[0], w_t[1:1 + t.shape[0]], w_t[1 + t.shape[0]:]  # w_0, w_t, w_{t+1} [·, B]
            mass = jnp.sum(w_now, axis=1)                                      # E_D[w_t]             [n_t]
            w_now = w_now * alive[None]                                        # α_t: flow out of t   [n_t, B]
            flow = (jnp.einsum("ti,ij,tj->t", w_now, k_nn, w_now) - 2 * jnp.einsum("ti,ij,tj->t", w_now, k_nx, w_next)
                    + jnp.einsum("ti,ij,tj->t", w_next, k_xx, w_next)) * B / ((B - 1) * mass**2)
            start = (jnp.sum(laplace_kernel(x0, x0, bw) * off) / (B * (B - 1))
                     - 2 * jnp.mean(laplace_kernel(x0, x, bw) @ w0) + w0 @ k_xx @ w0 * B / (B - 1))
            return (start + (H - 1) * jnp.mean(flow)) / H if H > 1 else start

        def step(carry, k):
            net, opt_state = carry
            k_rows, k_next, k_s0, k_a0, k_t = jax.random.split(k, 5)
            rows = jax.random.randint(k_rows, (B,), 0, n)
            next_obs = data["next_obs"][rows]
            x_next = self._normalize(data, next_obs, self.target_policy.sample(params, next_obs, k_next))
            s0 = self.init_sampler(pool, k_s0, B)
            x0 = self._normalize(data, s0, self.target_policy.sample(params, s0, k_a0))
            t = jax.random.randint(k_t, (self.n_times,), 0, max(H - 1, 1)).astype(jnp.float32)
            loss, grads = jax.value_and_grad(loss_fn)(net, data["x"][rows], x_next, data["not_terminal"][rows], x0, t)
            updates, opt_state = optimizer.update(grads, opt_state, net)
            return (optax.apply_updates(net, updates), opt_state), loss

        (net, _), _ = jax.lax.scan(step, (net, optimizer.init(net)), jax.random.split(k_train, self.steps))
        return net

    def sample_values(self, models, gamma, params, key):
        data, pool = models
        k_train, k_rows, k_t = jax.random.split(key, 3)
        net = self._train(data, pool, params, k_train)
        rows = jax.random.randint(k_rows, (self.n_value,), 0, data["x"].shape[0])
        logits = jnp.arange(self.horizon, dtype=jnp.float32) * jnp.log(jnp.asarray(gamma, jnp.float32))
        t = jax.random.categorical(k_t, logits, shape=(self.n_value,)).astype(jnp.float32)
        inputs = jnp.concatenate([data["x"][rows], (t / self.horizon)[:, None]], -1)
        w = jax.nn.softplus(mlp_apply(net, inputs, "leaky_relu")[..., 0])
        values = horizon_sum(self.horizon, gamma) * w * data["rewards"][rows]
        return values, first_nonfinite(values)
