"""Action distributions against scipy.stats and by change of variables."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats as st
from scipy import integrate

from a4wd_jax import distributions as dist

RNG = np.random.default_rng(0)
MEAN = RNG.normal(size=(3, 2))
LOG_STD = 0.5 * RNG.normal(size=(3, 2))
GAUSS_HEAD = np.concatenate([MEAN, LOG_STD], axis=-1)
RAW = RNG.normal(size=(3, 4))
# The Beta head's parameters, 1 + softplus(raw), computed here with numpy.
ALPHA = 1.0 + np.log1p(np.exp(RAW[:, :2]))
BETA = 1.0 + np.log1p(np.exp(RAW[:, 2:]))


def _f64(x):
    return np.asarray(x, np.float64)


@pytest.mark.parametrize("kind", ["clipped_gaussian", "unclipped_gaussian"])
def test_gaussian_log_prob_is_of_the_unclipped_sample(kind):
    x = 2.0 * RNG.normal(size=(3, 2))  # many beyond +-1
    ref = st.norm(MEAN, np.exp(LOG_STD)).logpdf(x).sum(-1)
    lp = dist.log_prob(kind, jnp.asarray(GAUSS_HEAD, jnp.float32), jnp.asarray(x))
    np.testing.assert_allclose(lp, ref, rtol=1e-5)
    h = dist.entropy(kind, jnp.asarray(GAUSS_HEAD, jnp.float32), None)
    ref = st.norm(MEAN, np.exp(LOG_STD)).entropy().sum(-1)
    np.testing.assert_allclose(h, ref, rtol=1e-6)


def test_action_paths():
    x = jnp.array([-3.0, -0.5, 0.0, 0.7, 2.5])
    np.testing.assert_array_equal(
        dist.to_action("clipped_gaussian", x),
        np.array([-1.0, -0.5, 0.0, 0.7, 1.0], np.float32),
    )
    np.testing.assert_array_equal(dist.to_action("unclipped_gaussian", x), x)
    # float32 throughout: rtol 1e-6 is a few ulp.
    np.testing.assert_allclose(dist.to_action("tanh_gaussian", x), np.tanh(x), 1e-6)
    head = jnp.array([[3.0, -0.2, 0.0, 0.0]])  # means 3 and -0.2
    np.testing.assert_allclose(
        dist.mode_action("clipped_gaussian", head), [[1, -0.2]], rtol=1e-6
    )
    np.testing.assert_allclose(
        dist.mode_action("tanh_gaussian", head),
        [[np.tanh(3.0), np.tanh(-0.2)]],
        rtol=1e-6,
    )


def test_tanh_log_prob_is_the_density_of_the_squashed_action():
    u = 1.5 * RNG.normal(size=(3, 2))
    a = np.tanh(u)
    # Change of variables written independently: p_a(a) = p_u(atanh a) / (1 - a^2).
    ref = (
        st.norm(MEAN, np.exp(LOG_STD)).logpdf(np.arctanh(a)) - np.log1p(-(a**2))
    ).sum(-1)
    lp = dist.log_prob("tanh_gaussian", jnp.asarray(GAUSS_HEAD), jnp.asarray(u))
    np.testing.assert_allclose(lp, ref, rtol=1e-4)
    # One component's density integrates to 1 over (-1, 1).
    mu, sigma = 0.7, 0.9

    def density(a):
        head = jnp.array([[mu, math.log(sigma)]])
        lp = dist.log_prob("tanh_gaussian", head, jnp.array([[np.arctanh(a)]]))
        return float(jnp.exp(lp[0]))

    total, _ = integrate.quad(density, -1 + 1e-9, 1 - 1e-9, limit=200)
    assert total == pytest.approx(1.0, abs=1e-4)
    # Far in the tails the stable log-determinant is -2 |u| + 2 log 2, finite.
    big = jnp.array([-60.0, 60.0])
    np.testing.assert_allclose(
        dist.tanh_log_det(big), -2 * 60.0 + 2 * math.log(2.0), rtol=1e-6
    )


def test_tanh_entropy_estimate_matches_monte_carlo_and_penalises_bang_bang():
    head = jnp.asarray(GAUSS_HEAD, jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(1), 4000)
    est = np.asarray(jax.vmap(lambda k: dist.entropy("tanh_gaussian", head, k))(keys))
    # -E[log p(a)] from numpy samples and the change-of-variables density.
    u = MEAN + np.exp(LOG_STD) * RNG.normal(size=(100_000, 3, 2))
    logp = st.norm(MEAN, np.exp(LOG_STD)).logpdf(u) - np.log1p(-(np.tanh(u) ** 2))
    mc = -logp.sum(-1).mean(0)
    np.testing.assert_allclose(est.mean(0), mc, atol=0.03)

    # The squashed entropy of a centred policy falls once sigma grows past ~1 (the
    # samples pile up at +-1), while the base Gaussian's grows without bound.
    def mean_entropy(sigma):
        h = jnp.array([[0.0, math.log(sigma)]])
        return float(
            jnp.mean(jax.vmap(lambda k: dist.entropy("tanh_gaussian", h, k))(keys))
        )

    assert mean_entropy(3.0) < mean_entropy(1.0) - 0.3
    # The estimate is reparameterised: finite gradients w.r.t. mean and log-std.
    g = jax.grad(lambda h: dist.entropy("tanh_gaussian", h, keys[0]).sum())(head)
    assert np.all(np.isfinite(g)) and np.any(g[:, :2] != 0) and np.any(g[:, 2:] != 0)


def test_beta_against_scipy():
    head = jnp.asarray(RAW)
    a = RNG.uniform(-0.99, 0.99, size=(3, 2))
    ref = (st.beta(ALPHA, BETA).logpdf((a + 1) / 2) - math.log(2)).sum(-1)
    np.testing.assert_allclose(
        dist.log_prob("beta", head, jnp.asarray(a)), ref, rtol=1e-5
    )
    # Entropy of a = 2x - 1: H(x) + log 2 per component.
    h_ref = (st.beta(ALPHA, BETA).entropy() + math.log(2)).sum(-1)
    np.testing.assert_allclose(dist.entropy("beta", head, None), h_ref, rtol=1e-5)
    # The deterministic action is the mean, 2 alpha / (alpha + beta) - 1.
    np.testing.assert_allclose(
        dist.mode_action("beta", head), 2 * st.beta(ALPHA, BETA).mean() - 1, rtol=1e-5
    )
    np.testing.assert_allclose(
        dist.action_std("beta", head), 2 * st.beta(ALPHA, BETA).std(), rtol=1e-5
    )
    keys = jax.random.split(jax.random.PRNGKey(2), 20_000)
    samples = _f64(jax.vmap(lambda k: dist.sample("beta", head, k))(keys))
    np.testing.assert_allclose(
        samples.mean(0), 2 * st.beta(ALPHA, BETA).mean() - 1, atol=0.02
    )


def test_beta_stays_inside_and_finite_at_extreme_heads():
    # alpha ~ 1e3, beta = 1 piles the samples at +1; the clip keeps them inside.
    head = jnp.array([[1e3, -1e3, -1e3, 1e3]], jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(3), 256)
    x = jax.vmap(lambda k: dist.sample("beta", head, k))(keys)
    assert np.all(np.abs(np.asarray(x)) < 1.0)
    lp = jax.vmap(lambda s: dist.log_prob("beta", head, s))(x)
    assert np.all(np.isfinite(lp))
    g = jax.grad(lambda h: dist.log_prob("beta", h, x[0]).sum())(head)
    assert np.all(np.isfinite(g))


def test_unknown_kind_is_refused():
    with pytest.raises(ValueError, match="unknown policy_dist 'gamma'"):
        dist.check_kind("gamma")


@pytest.mark.parametrize(
    "mean, std", [(1.0, 0.6), (1.5, 0.6), (0.3, 0.1), (-0.2, 2.0), (-3.0, 0.5)]
)
def test_clipped_gaussian_mean_against_numerical_integration(mean, std):
    want = integrate.quad(
        lambda u: np.clip(u, -1.0, 1.0) * st.norm.pdf(u, mean, std), -np.inf, np.inf
    )[0]
    got = dist.clipped_gaussian_mean(jnp.float32(mean), jnp.float32(std))
    assert float(got) == pytest.approx(want, abs=2e-6)
    # A narrow Gaussian inside the bounds is its mean; far outside, the bound.
    assert float(dist.clipped_gaussian_mean(jnp.float32(0.3), jnp.float32(1e-3))) == (
        pytest.approx(0.3, abs=1e-6)
    )
