"""The paper's actor-critic: shapes, SB3's initialisation, Gaussian helpers."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax.distributions import gaussian_entropy, gaussian_log_prob
from a4wd_jax.networks import ActorCritic


def test_paper_network_shapes_and_initialisation():
    model = ActorCritic(action_size=5)
    params = model.init(jax.random.PRNGKey(0), jnp.zeros((1, 28)))["params"]
    head, value = model.apply({"params": params}, jnp.ones((7, 28)))
    assert head.shape == (7, 10) and value.shape == (7,)
    # Gaussian head: the means, then the state-independent log-std (0) broadcast.
    assert np.all(np.asarray(head[:, 5:]) == 0.0)
    # 300-600-600 trunk, 600 value layer: weights 28x300 + 300x600 + 600x600 + 600x5 +
    # 600x600 + 600x1, biases 300 + 600 + 600 + 5 + 600 + 1, log_std 5.
    weights = 28 * 300 + 300 * 600 + 600 * 600 + 600 * 5 + 600 * 600 + 600
    biases = 300 + 600 + 600 + 5 + 600 + 1
    count = sum(x.size for x in jax.tree_util.tree_leaves(params))
    assert count == weights + biases + 5
    # Orthogonal with SB3's gains: all singular values equal the gain.
    gains = {
        "trunk_0": math.sqrt(2),
        "trunk_1": math.sqrt(2),
        "trunk_2": math.sqrt(2),
        "value_0": math.sqrt(2),
        "policy_head": 0.01,
        "value_head": 1.0,
    }
    for name, gain in gains.items():
        sv = np.linalg.svd(np.asarray(params[name]["kernel"]), compute_uv=False)
        np.testing.assert_allclose(sv, gain, rtol=1e-4)
        assert np.all(np.asarray(params[name]["bias"]) == 0.0)
    assert np.all(np.asarray(params["log_std"]) == 0.0)


def test_gaussian_log_prob_and_entropy_by_hand():
    # x = (1, 0), mean = (0, 0), sigma = (1, 2): log p = -0.5 * 1 - 0 - 0.5 log 2pi
    # + (-0 - log 2 - 0.5 log 2pi) = -0.5 - log 2 - log 2pi = -3.031024.
    log_std = jnp.log(jnp.array([1.0, 2.0]))
    lp = gaussian_log_prob(jnp.array([1.0, 0.0]), jnp.zeros(2), log_std)
    assert float(lp) == pytest.approx(-0.5 - math.log(2) - math.log(2 * math.pi))
    # Entropy: sum(0.5 + 0.5 log 2pi + log sigma) = 2 * 1.418939 + 0.693147 = 3.531024.
    assert float(gaussian_entropy(log_std)) == pytest.approx(3.531024, abs=1e-6)
