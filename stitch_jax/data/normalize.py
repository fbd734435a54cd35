"""Per-dimension z-score normaliser, a pytree so it can be jitted and checkpointed."""

import flax.struct
import jax.numpy as jnp
import numpy as np


@flax.struct.dataclass
class Normalizer:
    """`mean [D]`, `std [D]`; `normalize` and `unnormalize` act on the last axis and are exact inverses."""

    mean: jnp.ndarray
    std: jnp.ndarray

    @classmethod
    def fit(cls, x, min_std: float = 1e-6) -> "Normalizer":
        """Fit on `x [N, D]` (population std, ddof 0), flooring the std at `min_std` for constant dims."""
        x = np.asarray(x, np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"Normalizer.fit needs a non-empty [N, D] array, got shape {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError(f"Normalizer.fit got a non-finite value at row {int(np.argmax(~np.isfinite(x).all(1)))}")
        return cls(mean=jnp.asarray(x.mean(0), jnp.float32),
                   std=jnp.asarray(np.maximum(x.std(0), min_std), jnp.float32))

    @classmethod
    def for_transitions(cls, transitions, min_std: float = 1e-6) -> "Normalizer":
        """Statistics over all rows of `concat(observations, actions)`: D = S + A."""
        return cls.fit(np.concatenate([transitions.observations, transitions.actions], axis=1), min_std)

    @staticmethod
    def column_bounds(transitions) -> np.ndarray:
        """Per-column range `[2, S+A]` (lower, upper) of the logged rows: states over observations and
        next_observations (so terminal states count), actions over actions."""
        states = np.concatenate([transitions.observations, transitions.next_observations], axis=0)
        actions = np.asarray(transitions.actions)
        return np.stack([np.concatenate([states.min(0), actions.min(0)]),
                         np.concatenate([states.max(0), actions.max(0)])]).astype(np.float32)

    @property
    def dim(self) -> int:
        return self.mean.shape[-1]

    def normalize(self, x):
        return (x - self.mean) / self.std

    def unnormalize(self, x):
        return x * self.std + self.mean

    def take(self, start: int, stop: int) -> "Normalizer":
        """Normaliser of dims `start:stop` (e.g. `take(0, S)` for states)."""
        return Normalizer(mean=self.mean[start:stop], std=self.std[start:stop])
