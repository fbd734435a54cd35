"""A learned termination model: the probability that a transition `(s, a)` ends its episode, for generated rows.

Generative estimators apply the task's termination predicate to generated states; a denoiser trained on logged
windows rarely generates the unhealthy state that follows a fall (no window row is ever such a state), so its
rollouts outlive the real ones. `TerminationModel` estimates p(s, a) = P(terminal | s, a) from the logged terminal
flags (true terminals only; timeouts are not terminations), so a rollout's row t can be weighted by its survival
probability Π_{k<t} (1 − p(s_k, a_k)) (the expected-termination weighting of learned-model rollouts, as in the
termination functions of model-based offline RL, e.g. MOPO, Yu et al. 2020, and of world models that predict a
"done" head, e.g. Hafner et al. 2020).

The probability is the least-squares regression of the 0/1 flag on normalised `concat(s, a)`, whose minimiser is
the conditional mean, i.e. P(terminal | s, a) (a Brier-score classifier): it is a `RewardModel` ensemble fitted with
the flag in place of the reward (held-out early stopping, bootstrap members), clipped to [0, 1].
"""

import flax.struct
import jax.numpy as jnp
import numpy as np

from stitch_jax.data.transitions import Transitions
from stitch_jax.reward import RewardModel


@flax.struct.dataclass
class TerminationModel:
    """`predict(obs [..., S], act [..., A]) -> [...]`: P(terminal | s, a) in [0, 1]; a pytree usable inside jit."""

    regressor: RewardModel

    @property
    def obs_dim(self) -> int:
        return self.regressor.obs_dim

    @property
    def act_dim(self) -> int:
        return self.regressor.act_dim

    def predict(self, obs, act):
        """`[...]` termination probabilities of rows `(obs [..., S], act [..., A])`."""
        return jnp.clip(self.regressor.predict(obs, act), 0.0, 1.0)

    @classmethod
    def fit(cls, transitions: Transitions, key, **kwargs) -> "TerminationModel":
        """Fit on the terminal flags of `transitions`; keywords are `RewardModel.fit_with_history`'s (ensemble size,
        widths, epochs, patience, ...). Refuses data whose flags are all equal (nothing to learn)."""
        if not isinstance(transitions, Transitions):
            raise TypeError(f"TerminationModel.fit needs a Transitions, got {type(transitions).__name__}")
        n_terminal = int(transitions.terminals.sum())
        if n_terminal == 0 or n_terminal == len(transitions):
            raise ValueError(f"TerminationModel.fit needs both terminal and non-terminal transitions; the data has "
                             f"{n_terminal} terminals in {len(transitions)} transitions")
        flags = Transitions(transitions.observations, transitions.actions, transitions.terminals.astype(np.float32),
                            transitions.next_observations, transitions.terminals, transitions.timeouts)
        return cls(RewardModel.fit(flags, key, **kwargs))


def survival_weights(p_terminal):
    """Π_{k<t} (1 − p_k) along the last axis: `[..., T]` termination probabilities -> `[..., T]` weights (1 at t = 0).

    Row t's weight is the probability that none of the transitions before it ended the rollout, so the transition
    (s_t, a_t) itself, which may end it, is paid in full, as the real environment pays it.
    """
    log_keep = jnp.log1p(-jnp.clip(p_terminal, 0.0, 1.0 - 1e-7))
    before = jnp.cumsum(log_keep, axis=-1) - log_keep
    return jnp.exp(before)
