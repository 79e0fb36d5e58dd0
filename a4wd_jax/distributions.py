"""Action distributions of the policy: what is sampled, stored, sent and scored.

Every kind (:data:`KINDS`, ``TrainConfig.policy_dist``: ``clipped_gaussian``, SB3's
and every preset's default; ``unclipped_gaussian``, an ablation only;
``tanh_gaussian``; ``brax_tanh_normal``; ``beta``, Chou, Maturana and Scherer, ICML
2017) reads the policy network's raw head ``head [..., 2A]`` (see
:class:`a4wd_jax.networks.ActorCritic`) and keeps apart the **stored sample** ``x``
(`sample`: what the rollout keeps for the log-probability ratio), the **env action**
``a = to_action(x)`` (the car is driven by ``clip(a, -1, 1)`` and Eq. 2 is charged on
``a``) and the **deterministic action** ``mode_action(head)`` (what evaluation laps
drive); `log_prob`, `entropy` and `action_std` score them. Samples and actions are
``[..., A]``, log-probabilities and entropies ``[...]``. Pure functions, jittable.

Details (each kind's sample, action, log-probability, entropy and deterministic
action): docs/training.md, "Action path".
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.scipy.special import betaln, digamma

KINDS = (
    "clipped_gaussian",
    "unclipped_gaussian",
    "tanh_gaussian",
    "brax_tanh_normal",
    "beta",
)
GAUSSIAN = ("clipped_gaussian", "unclipped_gaussian", "tanh_gaussian")  # log-std head
TANH = ("tanh_gaussian", "brax_tanh_normal")  # a = tanh(u)
BRAX_MIN_STD = 1e-3  # brax's NormalTanhDistribution min_std
BETA_EPS = 1e-6  # samples of x ~ Beta are kept inside (eps, 1 - eps)
SATURATED = 0.99  # |a| above this counts as a saturated (bang-bang) action

_LOG_2PI = math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


def check_kind(kind: str) -> str:
    if kind not in KINDS:
        raise ValueError(f"unknown policy_dist {kind!r}: expected one of {KINDS}")
    return kind


def split_head(head: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``head [..., 2A]`` -> its two halves ``[..., A]`` (mean and log-std, or the
    raw alpha and beta)."""
    a = head.shape[-1] // 2
    return head[..., :a], head[..., a:]


def gaussian_params(kind: str, head: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(mean, log_std)`` of a Gaussian kind's head (of the pre-squash ``u`` for
    the tanh kinds); ``brax_tanh_normal``'s scale is ``softplus(raw) + 0.001``."""
    mean, second = split_head(head)
    if kind == "brax_tanh_normal":
        return mean, jnp.log(jax.nn.softplus(second) + BRAX_MIN_STD)
    return mean, second


# Diagonal Gaussian and the tanh squash: the building blocks.


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log density of a diagonal Gaussian, summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian: sum(0.5 + 0.5 log(2 pi) + log_std)."""
    return jnp.sum(0.5 + 0.5 * _LOG_2PI + log_std, axis=-1)


def tanh_log_det(u: jax.Array) -> jax.Array:
    """``log(1 - tanh(u)^2)`` elementwise, stable for large |u| (no cancellation)."""
    return 2.0 * (_LOG_2 - u - jax.nn.softplus(-2.0 * u))


def beta_params(head: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``alpha, beta = 1 + softplus(raw)``, each ``[..., A]``."""
    raw_a, raw_b = split_head(head)
    return 1.0 + jax.nn.softplus(raw_a), 1.0 + jax.nn.softplus(raw_b)


def beta_log_prob(x01: jax.Array, alpha: jax.Array, beta: jax.Array) -> jax.Array:
    """Log density of Beta(alpha, beta) at x in (0, 1), elementwise."""
    return (
        (alpha - 1.0) * jnp.log(x01)
        + (beta - 1.0) * jnp.log1p(-x01)
        - betaln(alpha, beta)
    )


def beta_entropy(alpha: jax.Array, beta: jax.Array) -> jax.Array:
    """Entropy of Beta(alpha, beta) on (0, 1), elementwise."""
    total = alpha + beta
    return (
        betaln(alpha, beta)
        - (alpha - 1.0) * digamma(alpha)
        - (beta - 1.0) * digamma(beta)
        + (total - 2.0) * digamma(total)
    )


# The interface the trainer uses.


def sample(kind: str, head: jax.Array, key: jax.Array) -> jax.Array:
    """The stored sample ``x [..., A]`` (see the module docstring)."""
    if kind == "beta":
        alpha, beta = beta_params(head)
        x01 = jax.random.beta(key, alpha, beta, dtype=head.dtype)
        x01 = jnp.clip(x01, BETA_EPS, 1.0 - BETA_EPS)
        return 2.0 * x01 - 1.0
    mean, log_std = gaussian_params(kind, head)
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)


def to_action(kind: str, x: jax.Array) -> jax.Array:
    """The env action of a stored sample."""
    if kind == "clipped_gaussian":
        return jnp.clip(x, -1.0, 1.0)
    if kind in TANH:
        return jnp.tanh(x)
    return x


def log_prob(kind: str, head: jax.Array, x: jax.Array) -> jax.Array:
    """``log pi(x)`` of a stored sample, summed over the action's components.

    For ``tanh_gaussian`` it is the density of the squashed action ``tanh(x)``
    (the Gaussian's minus the log-determinant of the squash); for ``beta`` that of
    ``a = x`` on (-1, 1) (the density on (0, 1) minus log 2 per component).
    """
    if kind == "beta":
        alpha, beta = beta_params(head)
        x01 = jnp.clip(0.5 * (x + 1.0), BETA_EPS, 1.0 - BETA_EPS)
        return jnp.sum(beta_log_prob(x01, alpha, beta) - _LOG_2, axis=-1)
    mean, log_std = gaussian_params(kind, head)
    lp = gaussian_log_prob(x, mean, log_std)
    if kind in TANH:
        lp = lp - jnp.sum(tanh_log_det(x), axis=-1)
    return lp


def entropy(kind: str, head: jax.Array, key: jax.Array) -> jax.Array:
    """Entropy of the distribution of the env action (``[...]``).

    Exact for the Gaussians (of the unclipped sample, as SB3) and for ``beta``; a
    one-sample, reparameterised estimate for the tanh kinds (``key`` draws it).
    """
    if kind == "beta":
        alpha, beta = beta_params(head)
        return jnp.sum(beta_entropy(alpha, beta) + _LOG_2, axis=-1)
    mean, log_std = gaussian_params(kind, head)
    h = gaussian_entropy(log_std)
    if kind in TANH:
        u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
        h = h + jnp.sum(tanh_log_det(u), axis=-1)
    return h


def mode_action(kind: str, head: jax.Array) -> jax.Array:
    """The deterministic env action (evaluation laps)."""
    if kind == "beta":
        alpha, beta = beta_params(head)
        return 2.0 * alpha / (alpha + beta) - 1.0
    mean, _ = split_head(head)
    return to_action(kind, mean)


def clipped_gaussian_mean(mean: jax.Array, std: jax.Array) -> jax.Array:
    """``E[clip(u, -1, 1)]`` for ``u ~ N(mean, std)``: the action the car receives on
    average under the clipped Gaussian (element-wise, closed form).

    With ``a = (-1 - mean) / std``, ``b = (1 - mean) / std``, ``Phi`` and ``phi`` the
    standard normal's distribution and density: ``-Phi(a) + (1 - Phi(b)) + mean
    (Phi(b) - Phi(a)) - std (phi(b) - phi(a))``. It differs from the deterministic
    action ``clip(mean, -1, 1)`` where the spread reaches a bound: a mean of 1 with
    ``std`` 0.6 gives 0.76, not 1.
    """
    a, b = (-1.0 - mean) / std, (1.0 - mean) / std
    cdf_a, cdf_b = jax.scipy.stats.norm.cdf(a), jax.scipy.stats.norm.cdf(b)
    pdf_a, pdf_b = jax.scipy.stats.norm.pdf(a), jax.scipy.stats.norm.pdf(b)
    return -cdf_a + (1.0 - cdf_b) + mean * (cdf_b - cdf_a) - std * (pdf_b - pdf_a)


def action_std(kind: str, head: jax.Array) -> jax.Array:
    """Per-component spread ``[..., A]``: the Gaussian's sigma (before the clip or
    the squash) or the Beta action's standard deviation on (-1, 1)."""
    if kind == "beta":
        alpha, beta = beta_params(head)
        total = alpha + beta
        return 2.0 * jnp.sqrt(alpha * beta / (total * total * (total + 1.0)))
    _, log_std = gaussian_params(kind, head)
    return jnp.exp(log_std)
