"""The paper's actor-critic network (flax), with Stable-Baselines3's initialisation.

:class:`ActorCritic` is one MLP (Bári & Palkovics 2025, "Network"): a shared trunk of
ReLU layers (300, 600, 600) feeds a linear policy head and, through one more 600-unit
ReLU layer of its own, a linear value head; orthogonal weights with SB3's gains. The
policy head's output depends on the action distribution
(:mod:`a4wd_jax.distributions`), but its shape does not: ``head [..., 2A]``, the
means and a log-std (a parameter, or with ``std_head="network"`` a second output of
the trunk), brax's raw scales, the Beta's raw alpha and beta, or, with ``use_sde``
(generalised state-dependent exploration, Raffin et al. 2022), the spread of the noise
``z @ E`` (:func:`sde_matrices`, :func:`sde_noise`, :func:`sde_sigma`).

Details (gains, each head's initialisation, gSDE): docs/training.md, "Network" and
"Exploration levers".
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from a4wd_jax.distributions import BRAX_MIN_STD

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # bounds of a network's log-std output
SDE_EPS = 1e-6  # SB3's epsilon under the square root of the gSDE variance


def softplus_inverse(y: float) -> float:
    """``x`` with ``softplus(x) = y`` (y > 0)."""
    return y + math.log(-math.expm1(-y))


class ActorCritic(nn.Module):
    """Shared-trunk actor-critic.

    Attributes:
      action_size: number of action components ``A``.
      trunk: widths of the shared ReLU layers (paper: 300, 600, 600).
      value_layers: widths of the value branch's own ReLU layers (paper: 600).
      log_std_init: initial log standard deviation of the Gaussian policies (of the
        gSDE weights with ``use_sde``).
      policy_dist: one of :data:`a4wd_jax.distributions.KINDS`.
      std_head: ``"parameter"`` (SB3) or ``"network"`` (Gaussian kinds only).
      use_sde, full_std, learn_features: generalised state-dependent exploration.
    """

    action_size: int
    trunk: Sequence[int] = (300, 600, 600)
    value_layers: Sequence[int] = (600,)
    log_std_init: float = 0.0
    policy_dist: str = "clipped_gaussian"
    std_head: str = "parameter"
    use_sde: bool = False
    full_std: bool = True
    learn_features: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, with_latent: bool = False):
        """Args: obs [..., obs]; with_latent: also return the gSDE features.

        Returns:
          policy head [..., 2A], value [...] (and, with ``with_latent``, the
          features ``z [..., L]`` the gSDE noise multiplies, stop-gradient unless
          ``learn_features``).
        """
        hidden = nn.initializers.orthogonal(math.sqrt(2.0))
        zeros = nn.initializers.zeros
        x = obs
        for i, width in enumerate(self.trunk):
            x = nn.relu(
                nn.Dense(width, kernel_init=hidden, bias_init=zeros, name=f"trunk_{i}")(
                    x
                )
            )
        head, latent = self._policy_head(x)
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
        if with_latent:
            return head, value, latent
        return head, value

    def _policy_head(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The policy head ``[..., 2A]`` on the trunk's features ``x`` and the gSDE
        features (``x`` itself, stop-gradient unless ``learn_features``)."""
        a = self.action_size
        small = nn.initializers.orthogonal(0.01)
        zeros = nn.initializers.zeros
        latent = x if self.learn_features else jax.lax.stop_gradient(x)
        if self.policy_dist == "beta":
            raw = nn.Dense(
                2 * a, kernel_init=small, bias_init=zeros, name="policy_head"
            )
            return raw(x), latent
        mean = nn.Dense(a, kernel_init=small, bias_init=zeros, name="policy_head")(x)
        if self.policy_dist == "brax_tanh_normal":
            start = softplus_inverse(math.exp(self.log_std_init) - BRAX_MIN_STD)
            raw = nn.Dense(
                a,
                kernel_init=small,
                bias_init=nn.initializers.constant(start),
                name="scale_head",
            )(x)
            return jnp.concatenate([mean, raw], -1), latent
        if self.use_sde:
            shape = (x.shape[-1], a if self.full_std else 1)
            log_sigma = self.param(
                "sde_log_std", nn.initializers.constant(self.log_std_init), shape
            )
            sigma2 = jnp.broadcast_to(jnp.exp(2.0 * log_sigma), (x.shape[-1], a))
            variance = jnp.square(latent) @ sigma2.astype(x.dtype)
            log_std = 0.5 * jnp.log(variance + SDE_EPS)
        elif self.std_head == "network":
            log_std = nn.Dense(
                a,
                kernel_init=small,
                bias_init=nn.initializers.constant(self.log_std_init),
                name="log_std_head",
            )(x)
            log_std = jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
        else:
            param = self.param(
                "log_std", nn.initializers.constant(self.log_std_init), (a,)
            )
            log_std = jnp.broadcast_to(param, mean.shape).astype(mean.dtype)
        return jnp.concatenate([mean, log_std], -1), latent


def sde_sigma(params, action_size: int) -> jax.Array:
    """``sigma [L, A]`` of a gSDE policy's parameters (``exp(sde_log_std)``)."""
    log_sigma = params["params"]["sde_log_std"]
    return jnp.broadcast_to(jnp.exp(log_sigma), (log_sigma.shape[0], action_size))


def sde_matrices(params, action_size: int, key: jax.Array, n: int) -> jax.Array:
    """``n`` exploration matrices ``E [n, L, A]``, ``E ~ N(0, sigma^2)`` element-wise
    (SB3 ``sample_weights``; one per env)."""
    sigma = sde_sigma(params, action_size)
    return sigma * jax.random.normal(key, (n, *sigma.shape), sigma.dtype)


def sde_noise(latent: jax.Array, matrices: jax.Array) -> jax.Array:
    """The gSDE noise ``z @ E`` of each env: ``latent [n, L]``, ``matrices [n, L, A]``
    -> ``[n, A]`` (SB3 ``get_noise``)."""
    return jnp.einsum("nl,nla->na", latent, matrices)
