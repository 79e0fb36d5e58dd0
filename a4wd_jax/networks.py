"""The paper's actor-critic network (flax), with Stable-Baselines3's initialisation.

One MLP (Bári & Palkovics 2025, "Network"): a shared trunk of ReLU layers (300, 600,
600) feeds a linear policy head and, through one more 600-unit ReLU layer of its own,
a linear value head. Weights are orthogonal with SB3's gains
(``ActorCritic.init_weights``): sqrt(2) for hidden layers, 0.01 for the policy head, 1
for the value head; biases 0.

The policy head's output depends on the action distribution
(:mod:`a4wd_jax.distributions`), but its shape does not: ``head [..., 2A]``.

* Gaussian kinds (SB3): the head's ``A`` means, then a state-independent log standard
  deviation (a parameter ``log_std`` initialised to ``log_std_init``, SB3's
  ``log_std_init`` = 0) broadcast over the batch.
* ``beta``: ``2 A`` state-dependent outputs, the raw alpha and beta (0.01 gain: at
  initialisation alpha = beta ~ 1 + softplus(0) = 1.69, a symmetric bell on [-1, 1]).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class ActorCritic(nn.Module):
    """Shared-trunk actor-critic.

    Attributes:
      action_size: number of action components ``A``.
      trunk: widths of the shared ReLU layers (paper: 300, 600, 600).
      value_layers: widths of the value branch's own ReLU layers (paper: 600).
      log_std_init: initial log standard deviation of the Gaussian policies.
      policy_dist: one of :data:`a4wd_jax.distributions.KINDS`.
    """

    action_size: int
    trunk: Sequence[int] = (300, 600, 600)
    value_layers: Sequence[int] = (600,)
    log_std_init: float = 0.0
    policy_dist: str = "clipped_gaussian"

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Args: obs [..., obs]. Returns: policy head [..., 2A], value [...]."""
        hidden = nn.initializers.orthogonal(math.sqrt(2.0))
        zeros = nn.initializers.zeros
        x = obs
        for i, width in enumerate(self.trunk):
            x = nn.relu(
                nn.Dense(width, kernel_init=hidden, bias_init=zeros, name=f"trunk_{i}")(
                    x
                )
            )
        beta = self.policy_dist == "beta"
        head = nn.Dense(
            2 * self.action_size if beta else self.action_size,
            kernel_init=nn.initializers.orthogonal(0.01),
            bias_init=zeros,
            name="policy_head",
        )(x)
        if not beta:
            log_std = self.param(
                "log_std",
                nn.initializers.constant(self.log_std_init),
                (self.action_size,),
            )
            head = jnp.concatenate(
                [head, jnp.broadcast_to(log_std, head.shape).astype(head.dtype)], -1
            )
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
        return head, value
