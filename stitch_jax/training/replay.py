"""A fixed-size ring replay buffer of transitions, as a pytree (lives in a jitted scan carry and in checkpoints)."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class ReplayBuffer:
    """`capacity` rows of `obs [R, S]`, `action [R, A]`, `reward [R]`, `next_obs [R, S]`, `terminal [R]` (1.0 where
    the transition entered a terminal state; time-limit truncations are not terminal); `cursor` is the next row to
    write, `size` the rows filled (both int32 scalars). Once full, the oldest rows are overwritten first."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array
    cursor: jax.Array
    size: jax.Array

    @classmethod
    def create(cls, capacity: int, obs_dim: int, act_dim: int) -> "ReplayBuffer":
        zeros = lambda *shape: jnp.zeros(shape, jnp.float32)  # noqa: E731
        return cls(zeros(capacity, obs_dim), zeros(capacity, act_dim), zeros(capacity), zeros(capacity, obs_dim),
                   zeros(capacity), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    @property
    def capacity(self) -> int:
        return self.reward.shape[0]

    def add(self, obs, action, reward, next_obs, terminal) -> "ReplayBuffer":
        """Append N rows (`obs [N, S]`, ..., `terminal [N]`) at the cursor, wrapping around; needs N <= capacity."""
        n = reward.shape[0]
        if n > self.capacity:
            raise ValueError(f"cannot add {n} rows to a replay buffer of capacity {self.capacity}")
        rows = (self.cursor + jnp.arange(n, dtype=jnp.int32)) % self.capacity
        put = lambda buf, x: buf.at[rows].set(x.astype(buf.dtype))  # noqa: E731
        return self.replace(obs=put(self.obs, obs), action=put(self.action, action), reward=put(self.reward, reward),
                            next_obs=put(self.next_obs, next_obs), terminal=put(self.terminal, terminal),
                            cursor=(self.cursor + n) % self.capacity, size=jnp.minimum(self.size + n, self.capacity))

    def sample(self, key, batch_size: int) -> dict:
        """`batch_size` rows drawn uniformly with replacement from the filled ones -> dict of `[B, ...]` arrays
        (obs, action, reward, next_obs, terminal). The buffer must hold at least one row."""
        rows = jax.random.randint(key, (batch_size,), 0, jnp.maximum(self.size, 1))
        return {name: getattr(self, name)[rows] for name in ("obs", "action", "reward", "next_obs", "terminal")}
