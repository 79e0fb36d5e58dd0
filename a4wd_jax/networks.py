"""The paper's actor-critic network (flax), with Stable-Baselines3's initialisation.

One MLP (Bári & Palkovics 2025, "Network"): a shared trunk of ReLU layers (300, 600,
600) feeds a linear head for the policy mean and, through one more 600-unit ReLU layer
of its own, a linear value head. The policy is a diagonal Gaussian with a
state-independent log standard deviation initialised to 0 (SB3 ``log_std_init``).
Weights are orthogonal with SB3's gains (``ActorCriticPolicy.init_weights``): sqrt(2)
for hidden layers, 0.01 for the policy head, 1 for the value head; biases 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

_LOG_2PI = math.log(2.0 * math.pi)


class ActorCritic(nn.Module):
    """Shared-trunk actor-critic.

    Attributes:
      action_size: number of action components.
      trunk: widths of the shared ReLU layers (paper: 300, 600, 600).
      value_layers: widths of the value branch's own ReLU layers (paper: 600).
      log_std_init: initial log standard deviation of the policy.
    """

    action_size: int
    trunk: Sequence[int] = (300, 600, 600)
    value_layers: Sequence[int] = (600,)
    log_std_init: float = 0.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Args: obs [..., obs]. Returns: mean [..., A], log_std [A], value [...]."""
        hidden = nn.initializers.orthogonal(math.sqrt(2.0))
        zeros = nn.initializers.zeros
        x = obs
        for i, width in enumerate(self.trunk):
            x = nn.relu(
                nn.Dense(width, kernel_init=hidden, bias_init=zeros, name=f"trunk_{i}")(
                    x
                )
            )
        mean = nn.Dense(
            self.action_size,
            kernel_init=nn.initializers.orthogonal(0.01),
            bias_init=zeros,
            name="policy_head",
        )(x)
        v = x
        for i, width in enumerate(self.value_layers):
            v = nn.relu(
                nn.Dense(width, kernel_init=hidden, bias_init=zeros, name=f"value_{i}")(
                    v
                )
            )
        value = nn.Dense(
            1,
            kernel_init=nn.initializers.orthogonal(1.0),
            bias_init=zeros,
            name="value_head",
        )(v)[..., 0]
        log_std = self.param(
            "log_std", nn.initializers.constant(self.log_std_init), (self.action_size,)
        )
        return mean, log_std, value


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log density of a diagonal Gaussian, summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian: sum(0.5 + 0.5 log(2 pi) + log_std)."""
    return jnp.sum(0.5 + 0.5 * _LOG_2PI + log_std, axis=-1)
