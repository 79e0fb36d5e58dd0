"""Observation statistics as SB3's VecNormalize, and the rollout's action path, on a
scripted env whose observations and rewards are known in advance."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from a4wd_jax import config as cfg
from a4wd_jax import distributions as dist
from a4wd_jax import normalization as norm
from a4wd_jax import ppo
from a4wd_jax.networks import ActorCritic


def test_running_stats_equal_the_pooled_statistics():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (5, 17, 64)]
    stats = norm.init(4)
    for b in batches:
        stats = norm.update(stats, jnp.asarray(b, jnp.float32))
    data = np.concatenate(batches)
    # SB3's prior: mean 0, variance 1 with weight 1e-4, pooled with the data.
    c0, n = norm.INIT_COUNT, data.shape[0]
    mean = (n * data.mean(0)) / (n + c0)
    m2 = c0 * 1.0 + n * data.var(0) + data.mean(0) ** 2 * c0 * n / (n + c0)
    assert int(stats.count) == n
    np.testing.assert_allclose(norm.weight(stats), n + c0, rtol=1e-6)
    np.testing.assert_allclose(stats.mean, mean, rtol=1e-5)
    np.testing.assert_allclose(stats.var, m2 / (n + c0), rtol=1e-4)
    z = norm.normalize(stats, jnp.asarray(data[:3], jnp.float32))
    np.testing.assert_allclose(
        z, (data[:3] - mean) / np.sqrt(m2 / (n + c0) + 1e-8), 1e-4
    )
    # Clipped at +-10 (SB3 clip_obs).
    far = norm.normalize(stats, jnp.full((1, 4), 1e6, jnp.float32))
    np.testing.assert_array_equal(far, 10.0)


class ScriptedEnv:
    """B envs whose observation at step t is ``(t + i, 2 t)`` (env i) and whose reward
    is the sum of the action it receives, so a test can see the action path. Env 0
    is truncated (time limit) on reaching ``t = 2``."""

    observation_size = 2
    action_size = 2

    def __init__(self, batch: int):
        self.batch = batch

    def _state(self, t, reward):
        i = jnp.arange(self.batch, dtype=jnp.float32)
        obs = jnp.stack([t + i, 2.0 * t], axis=-1)
        trunc = ((t == 2.0) & (i == 0)).astype(jnp.float32)
        info = {
            "truncation": trunc,
            "final_obs": obs,
            "telemetry": {"lap_time": jnp.full(self.batch, jnp.nan)},
        }
        return State(t, obs, reward, trunc, {}, info)

    def reset(self, rng):
        return self._state(jnp.zeros(self.batch), jnp.zeros(self.batch))

    def step(self, state, action):
        return self._state(state.pipeline_state + 1.0, jnp.sum(action, axis=-1))


def _rollout(policy_dist, normalize_obs, with_model=False):
    config = dataclasses.replace(
        cfg.preset("tiny"),
        num_envs=4,
        rollout_steps=3,
        policy_dist=policy_dist,
        normalize_obs=normalize_obs,
        reward_scale=1.0,
    )
    env = ScriptedEnv(4)
    model = ActorCritic(action_size=2, trunk=(8,), value_layers=(8,), log_std_init=1.0)
    params = model.init(jax.random.PRNGKey(0), jnp.zeros((1, 2)))
    out = ppo.rollout(
        env,
        model.apply,
        params,
        env.reset(None),
        norm.init(2),
        jax.random.PRNGKey(1),
        config,
    )
    return (out, model, params, config) if with_model else out


def test_rollout_buffer_holds_the_normalised_observations():
    (_, stats, tr, last_value, _), model, params, config = _rollout(
        "clipped_gaussian", True, with_model=True
    )
    # Worked in numpy: step t merges the batch obs_t = (t + i, 2t) into the
    # statistics, then normalises it with them.
    c, mean, var = norm.INIT_COUNT, np.zeros(2), np.ones(2)
    i = np.arange(4.0)
    for t in range(3):
        obs = np.stack([t + i, np.full(4, 2.0 * t)], axis=-1)
        b_mean, b_var, n = obs.mean(0), obs.var(0), 4.0
        delta = b_mean - mean
        tot = c + n
        mean = mean + delta * n / tot
        var = (var * c + b_var * n + delta**2 * c * n / tot) / tot
        c = tot
        want = np.clip((obs - mean) / np.sqrt(var + 1e-8), -10, 10)
        np.testing.assert_allclose(tr.obs[t], want, rtol=1e-4, atol=1e-5)
        if t == 1:
            # Env 0 is truncated by this step: its reward is bootstrapped with V of
            # the final observation (2, 4), normalised with this step's statistics.
            final = (np.array([[2.0, 4.0]]) - mean) / np.sqrt(var + 1e-8)
            v = model.apply(params, jnp.asarray(final, jnp.float32))[1][0]
            np.testing.assert_allclose(
                tr.reward[1, 0],
                tr.env_reward[1, 0] + config.gamma * v,
                rtol=1e-5,
                atol=1e-6,
            )
            np.testing.assert_allclose(tr.reward[1, 1:], tr.env_reward[1, 1:])
    assert int(stats.count) == 12
    np.testing.assert_allclose(stats.mean, mean, rtol=1e-5)
    # The value after the rollout is of obs_3 with the final statistics.
    obs3 = np.stack([3 + i, np.full(4, 6.0)], axis=-1)
    z3 = np.clip((obs3 - mean) / np.sqrt(var + 1e-8), -10, 10)
    v3 = model.apply(params, jnp.asarray(z3, jnp.float32))[1]
    np.testing.assert_allclose(last_value, v3, rtol=1e-5, atol=1e-6)
    # Without normalisation the buffer holds the raw observations and the statistics
    # do not move.
    _, stats, tr, _, _ = _rollout("clipped_gaussian", False)
    np.testing.assert_array_equal(tr.obs[2], np.stack([2 + i, np.full(4, 4.0)], -1))
    assert int(stats.count) == 0


def test_env_receives_sb3s_clipped_action_and_the_buffer_the_sample():
    # sigma = e: most samples lie beyond +-1.
    _, _, tr, _, st = _rollout("clipped_gaussian", False)
    sample = np.asarray(tr.action)
    assert np.mean(np.abs(sample) > 1.0) > 0.3
    want = np.clip(sample, -1, 1).sum(-1)
    np.testing.assert_allclose(tr.env_reward, want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(
        st["saturated"], np.mean(np.abs(np.clip(sample, -1, 1)) > 0.99, axis=(0, 1))
    )
    np.testing.assert_allclose(st["policy_std"], np.e, rtol=1e-6)
    # The ablation sends the sample itself.
    _, _, tr, _, _ = _rollout("unclipped_gaussian", False)
    want = np.asarray(tr.action).sum(-1)
    np.testing.assert_allclose(tr.env_reward, want, rtol=1e-6, atol=1e-6)
    # The squashed Gaussian stores the pre-squash sample and sends its tanh.
    _, _, tr, _, _ = _rollout("tanh_gaussian", False)
    np.testing.assert_allclose(
        tr.env_reward, np.tanh(np.asarray(tr.action)).sum(-1), rtol=1e-5, atol=1e-6
    )


@pytest.mark.parametrize("kind", dist.KINDS)
def test_ratio_is_one_at_the_rollout_parameters(kind):
    # The update must score the stored sample on the stored (normalised)
    # observation with the rollout's own parameters: the ratio is exactly 1.
    (_, _, tr, _, _), model, params, config = _rollout(kind, True, with_model=True)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), tr)
    head, _ = model.apply(params, flat.obs)
    np.testing.assert_allclose(
        dist.log_prob(kind, head, flat.action), flat.log_prob, rtol=1e-6, atol=1e-6
    )
    batch = ppo.Batch(
        obs=flat.obs,
        action=flat.action,
        log_prob=flat.log_prob,
        value=flat.value,
        advantage=jnp.linspace(-1.0, 1.0, flat.value.shape[0]),
        returns=flat.value,
    )
    _, m = ppo.loss_fn(params, model.apply, batch, config, jax.random.PRNGKey(0))
    assert abs(float(m["approx_kl"])) < 1e-6 and float(m["clip_fraction"]) == 0.0
