"""Bring your own policies: any JAX function `(params, obs) -> (mean, log_std)` as a Policy, stacked params.

`from_apply` wraps a forward pass written anywhere (a flax `Module.apply`, a haiku `transform(...).apply`, a
hand-written MLP) into a (tanh-)Gaussian policy with log-density, scores (through `stitch_jax.policies.score`) and
sampling, so every estimator can evaluate it. `stack_params` stacks the params of several such policies along a
new leading axis `[P, ...]` (what `estimate` takes), and `load_stacked_params` reads one orbax checkpoint directory
per policy and stacks them in one call.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.checks import check_last_dim, format_shape, positive_int
from stitch_jax.policies.base import register_static
from stitch_jax.policies.gaussian import squashed_gaussian_log_prob, squashed_gaussian_sample

_SQUASHES = ("tanh", None)


@register_static
@dataclasses.dataclass(frozen=True)
class AppliedPolicy:
    """A Gaussian policy around a user's forward pass (see `from_apply`); static and hashable, so it passes
    through `jax.jit` / `vmap` like `GaussianPolicy`. Params are whatever pytree `apply_fn` takes."""

    apply_fn: Callable
    obs_dim: int
    act_dim: int
    squash: str | None = "tanh"
    log_std: tuple[float, ...] | None = None
    log_std_min: float = -20.0
    log_std_max: float = 2.0

    has_density = True  # the policy protocol's flag: log_prob is a true, normalised density

    def __post_init__(self):
        if not callable(self.apply_fn):
            raise TypeError(f"from_apply: apply_fn must be callable (params, obs) -> (mean, log_std), got "
                            f"{type(self.apply_fn).__name__}")
        object.__setattr__(self, "obs_dim", positive_int(self.obs_dim, "from_apply obs_dim"))
        object.__setattr__(self, "act_dim", positive_int(self.act_dim, "from_apply act_dim"))
        if self.squash not in _SQUASHES:
            raise ValueError(f"from_apply: squash must be one of {_SQUASHES}, got {self.squash!r}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(f"from_apply: need log_std_min < log_std_max, got {self.log_std_min} >= "
                             f"{self.log_std_max}")
        if self.log_std is not None:
            fixed = np.broadcast_to(np.asarray(self.log_std, np.float64), (self.act_dim,))
            if not np.isfinite(fixed).all():
                raise ValueError(f"from_apply: log_std must be finite, got {self.log_std!r}")
            object.__setattr__(self, "log_std", tuple(float(x) for x in fixed))

    # ------------------------------------------------------------------ forward pass
    def apply(self, params, obs) -> tuple[jax.Array, jax.Array]:
        """obs `[..., S]` -> (mean `[..., A]`, log_std `[..., A]`), both pre-squash; log_std clipped to
        [log_std_min, log_std_max]. With a fixed `log_std`, `apply_fn` returns the mean alone."""
        obs = check_last_dim(obs, self.obs_dim, "obs")
        out = self.apply_fn(params, obs)
        if self.log_std is None:
            if not (isinstance(out, (tuple, list)) and len(out) == 2):
                raise ValueError(f"from_apply: apply_fn must return (mean, log_std), got {_describe(out)}; for a "
                                 f"function returning the mean alone pass log_std=<fixed log σ>")
            mean, log_std = out
        else:
            if isinstance(out, (tuple, list)):
                raise ValueError(f"from_apply: with a fixed log_std, apply_fn must return the mean alone, got "
                                 f"{_describe(out)}")
            mean, log_std = out, jnp.asarray(self.log_std, jnp.float32)
        mean = jnp.asarray(mean, jnp.float32)
        want = obs.shape[:-1] + (self.act_dim,)
        if mean.shape != want:
            raise ValueError(f"from_apply: apply_fn's mean has shape {mean.shape} for obs {obs.shape}, expected "
                             f"{want} (act_dim {self.act_dim})")
        log_std = jnp.broadcast_to(jnp.asarray(log_std, jnp.float32), want)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)

    def log_prob(self, params, obs, act) -> jax.Array:
        """log π(a|s) summed over action dims (tanh Jacobian included when squashed); `[..., S]`, `[..., A]` ->
        `[...]`."""
        act = check_last_dim(act, self.act_dim, "act")
        mean, log_std = self.apply(params, obs)
        return squashed_gaussian_log_prob(mean, log_std, act, self.squash)

    def sample(self, params, obs, key: jax.Array) -> jax.Array:
        """One action per row of obs `[..., S]` -> `[..., A]` (in [-1, 1] when squashed)."""
        mean, log_std = self.apply(params, obs)
        return squashed_gaussian_sample(mean, log_std, key, self.squash)

    def mean_action(self, params, obs) -> jax.Array:
        """Deterministic action `[..., A]`: tanh(μ(s)) if squashed, else μ(s)."""
        mean, _ = self.apply(params, obs)
        return jnp.tanh(mean) if self.squash == "tanh" else mean

    # ------------------------------------------------------------------ parameters
    def init(self, key: jax.Array):
        raise TypeError("a from_apply policy has no initialiser of its own: initialise params with your library "
                        "(e.g. module.init) and stack several with stitch_jax.policies.stack_params")

    def init_stack(self, key: jax.Array, n: int):
        return self.init(key)

    def validate_params(self, params, leading: tuple = ()) -> tuple[int, ...]:
        """Check that every leaf of `params` has the leading batch axes `leading` (ints, or None = any size, the
        same on every leaf) and that `apply_fn` maps one policy's params and an obs `[S]` to a mean `[A]`
        (evaluated abstractly, no compute). Returns the leading shape found; ValueError naming the problem."""
        leaves = jax.tree_util.tree_flatten_with_path(params)[0]
        if not leaves:
            raise ValueError("from_apply policy params have no array leaves")
        leading = tuple(leading)
        found = None
        for path, leaf in leaves:
            shape = _shape(leaf)
            lead = shape[:len(leading)]
            if len(shape) < len(leading) or any(w is not None and w != g for w, g in zip(leading, lead)) \
                    or (found is not None and lead != found):
                want = found if found is not None else tuple("*" if w is None else w for w in leading)
                raise ValueError(f"params{jax.tree_util.keystr(path)} has shape {shape}, expected leading axes "
                                 f"{format_shape(want)} shared by every leaf (params of P policies stacked on "
                                 f"axis 0: stitch_jax.policies.stack_params)")
            found = lead
        one = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(_shape(x)[len(leading):], _dtype(x)), params)
        try:
            jax.eval_shape(self.apply, one, jax.ShapeDtypeStruct((self.obs_dim,), jnp.float32))
        except ValueError:
            raise  # the shape checks of `apply` already name the problem
        except Exception as err:
            raise ValueError(f"from_apply: apply_fn fails on one policy's params and an obs of shape "
                             f"({self.obs_dim},): {type(err).__name__}: {err}") from err
        return found


def _dtype(x):
    return getattr(x, "dtype", None) or np.asarray(x).dtype


def _describe(out) -> str:
    if isinstance(out, (tuple, list)):
        return f"a {type(out).__name__} of {len(out)}"
    return f"one array of shape {tuple(np.shape(out))}"


def from_apply(apply_fn: Callable, obs_dim: int, act_dim: int, *, squash: str | None = "tanh", log_std=None,
               log_std_min: float = -20.0, log_std_max: float = 2.0) -> AppliedPolicy:
    """A Policy from any JAX function `apply_fn(params, obs [..., S]) -> (mean [..., A], log_std [..., A])`.

    π(a|s) = N(mean, diag σ²) with log σ = log_std clipped to [log_std_min, log_std_max], passed through tanh
    into [-1, 1]^A when `squash="tanh"` (the default, as for SAC-style actors; the log-density then includes the
    tanh Jacobian) or used as is with `squash=None`. `log_std`: None (apply_fn returns both heads), or a fixed
    log σ (a number or `[A]`) for a function returning the mean alone (a deterministic actor with evaluation
    noise). A flax module: `from_apply(module.apply, S, A)` with params `{"params": ...}` as `module.init` gives
    them; a haiku transform: `from_apply(transformed.apply, S, A)` when its apply takes `(params, obs)`.

    The policy has `log_prob`, `sample`, `mean_action` and `validate_params`; its params are whatever `apply_fn`
    takes, several policies stacked on axis 0 (`stack_params`, `load_stacked_params`).
    """
    return AppliedPolicy(apply_fn, obs_dim, act_dim, squash=squash, log_std=log_std, log_std_min=float(log_std_min),
                         log_std_max=float(log_std_max))


def tree_difference(reference, other) -> str | None:
    """None when the pytrees `reference` and `other` have the same structure and leaf shapes, else a sentence
    naming the missing / unexpected leaves or the first leaf whose shape differs."""
    want, want_def = jax.tree_util.tree_flatten_with_path(reference)
    got, got_def = jax.tree_util.tree_flatten_with_path(other)
    want_paths = [jax.tree_util.keystr(p) for p, _ in want]
    got_paths = [jax.tree_util.keystr(p) for p, _ in got]
    if got_def != want_def:
        missing, extra = sorted(set(want_paths) - set(got_paths)), sorted(set(got_paths) - set(want_paths))
        return f"missing leaves {missing}, unexpected leaves {extra}" if missing or extra else \
            f"the same leaves in another tree structure ({got_def} vs {want_def})"
    for path, (_, a), (_, b) in zip(want_paths, want, got):
        if _shape(a) != _shape(b):
            return f"leaf {path} has shape {_shape(b)}, not {_shape(a)}"
    return None


def _shape(x) -> tuple:
    return tuple(x.shape) if hasattr(x, "shape") else tuple(np.shape(x))


def stack_params(params_list) -> dict:
    """Stack the params of P policies (a list of pytrees of the same structure and leaf shapes) along a new
    leading axis: every leaf becomes `[P, ...]`. ValueError naming the first policy whose tree, or leaf shape,
    differs from policy 0's."""
    params_list = list(params_list)
    if not params_list:
        raise ValueError("stack_params needs the params of at least one policy")
    if not jax.tree_util.tree_leaves(params_list[0]):
        raise ValueError("stack_params: policy 0's params have no array leaves")
    for i, params in enumerate(params_list[1:], start=1):
        difference = tree_difference(params_list[0], params)
        if difference is not None:
            raise ValueError(f"stack_params: policy {i}'s params differ from policy 0's ({difference}); policies "
                             f"stacked together need one architecture")
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack([jnp.asarray(x) for x in leaves]), *params_list)


def load_params(path, like=None):
    """One policy's params from an orbax checkpoint directory: a `stitch_jax.checkpoint` directory (its
    `manifest.json` beside `arrays/`) or a plain orbax PyTree checkpoint (`PyTreeCheckpointer().save(path, params)`,
    `StandardCheckpointer` too). `like`: a pytree (arrays or ShapeDtypeStructs) the result must match."""
    import orbax.checkpoint as ocp

    from stitch_jax import checkpoint

    path = pathlib.Path(path).absolute()
    if not path.is_dir():
        raise FileNotFoundError(f"no checkpoint directory at {path}")
    if (path / "manifest.json").exists():
        return checkpoint.restore(path, like=like)[0]
    try:
        params = ocp.PyTreeCheckpointer().restore(path)
    except Exception as err:
        raise ValueError(f"{path} is not an orbax checkpoint directory ({type(err).__name__}: {err})") from err
    params = jax.tree_util.tree_map(np.asarray, params)
    difference = None if like is None else tree_difference(like, params)
    if difference is not None:
        raise ValueError(f"checkpoint {path} does not match `like`: {difference}")
    return params


def load_stacked_params(paths, like=None) -> tuple[dict, list[str]]:
    """(params stacked `[P, ...]`, names) from one orbax checkpoint directory per policy (`load_params` each,
    then `stack_params`); the names are the directory names."""
    paths = [pathlib.Path(p) for p in paths]
    if not paths:
        raise ValueError("load_stacked_params needs at least one checkpoint directory")
    params = [load_params(p, like) for p in paths]
    try:
        stacked = stack_params(params)
    except ValueError as err:
        raise ValueError(f"{err} (checkpoints: {', '.join(map(str, paths))})") from None
    return stacked, [p.name for p in paths]
