"""PPO's pieces against values worked out by hand, and the presets against SPEC §1."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import config as cfg
from a4wd_jax import ppo


def test_gae_by_hand():
    # gamma 0.9, lambda 0.8 (gamma lambda = 0.72); env 0 runs on, env 1 terminates
    # at t = 1. Env 0: delta = (1 + 0.9 * 1.0 - 0.5, 2 + 0.9 * 1.5 - 1.0,
    # 3 + 0.9 * 2.0 - 1.5) = (1.4, 2.35, 3.3); A_2 = 3.3, A_1 = 2.35 + 0.72 * 3.3 =
    # 4.726, A_0 = 1.4 + 0.72 * 4.726 = 4.80272. Env 1: delta_1 = 2 - 1.0 = 1.0 (no
    # bootstrap past the end), A_1 = 1.0, A_0 = 1.4 + 0.72 * 1.0 = 2.12, A_2 = 3.3.
    reward = jnp.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
    value = jnp.array([[0.5, 0.5], [1.0, 1.0], [1.5, 1.5]])
    done = jnp.array([[0.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    adv, ret = ppo.compute_gae(reward, value, done, jnp.array([2.0, 2.0]), 0.9, 0.8)
    np.testing.assert_allclose(adv[:, 0], [4.80272, 4.726, 3.3], rtol=1e-6)
    np.testing.assert_allclose(adv[:, 1], [2.12, 1.0, 3.3], rtol=1e-6)
    np.testing.assert_allclose(ret, adv + value, rtol=1e-6)


def test_truncation_is_bootstrapped():
    # Truncated at t = 1 with V(final_obs) = 10: reward 2 + 0.9 * 10 = 11, and the
    # episode boundary cuts the recursion: delta_1 = 11 - 1.0 = 10, A_0 = 1.4 + 7.2.
    reward = ppo.bootstrap_truncation(
        jnp.array([1.0, 2.0, 3.0]), jnp.array([0.0, 1.0, 0.0]), jnp.full(3, 10.0), 0.9
    )
    np.testing.assert_allclose(reward, [1.0, 11.0, 3.0])
    adv, _ = ppo.compute_gae(
        reward[:, None],
        jnp.array([[0.5], [1.0], [1.5]]),
        jnp.array([[0.0], [1.0], [0.0]]),
        jnp.array([2.0]),
        0.9,
        0.8,
    )
    np.testing.assert_allclose(adv[:, 0], [8.6, 10.0, 3.3], rtol=1e-6)


def test_policy_loss_clipping_by_hand():
    # ratio (0.5, 1, 1.5), A (1, -1, 2), eps 0.2: min(rA, clip(r)A) = (min(0.5, 0.8),
    # -1, min(3, 2.4)) = (0.5, -1, 2.4); loss = -(1.9 / 3) = -0.633333.
    loss = ppo.policy_loss(jnp.array([0.5, 1.0, 1.5]), jnp.array([1.0, -1.0, 2.0]), 0.2)
    assert float(loss) == pytest.approx(-1.9 / 3, rel=1e-6)


def test_value_loss_sb3_clipping_by_hand():
    # V_new (1, 3), V_old (1.2, 2), returns (0, 4), clip 0.2: clipped prediction
    # (1.2 - 0.2, 2 + 0.2) = (1.0, 2.2); MSE = ((0 - 1)^2 + (4 - 2.2)^2) / 2 = 2.12.
    args = (jnp.array([1.0, 3.0]), jnp.array([1.2, 2.0]), jnp.array([0.0, 4.0]))
    assert float(ppo.value_loss(*args, 0.2)) == pytest.approx(2.12, rel=1e-6)
    # Without clipping: ((0 - 1)^2 + (4 - 3)^2) / 2 = 1.
    assert float(ppo.value_loss(*args, None)) == pytest.approx(1.0)


def test_advantage_normalisation():
    a = ppo.normalize(jnp.array([1.0, 2.0, 3.0, 6.0]))
    # mean 3, sample std (torch's, ddof 1) sqrt((4 + 1 + 0 + 9) / 3) = 2.160247.
    np.testing.assert_allclose(a, (np.array([1, 2, 3, 6]) - 3) / 2.160247, rtol=1e-5)


def test_learning_rate_schedule():
    paper = cfg.PRESETS["paper"]
    assert float(ppo.learning_rate(0, paper)) == pytest.approx(2.5e-4)
    assert float(ppo.learning_rate(1.5e9, paper)) == pytest.approx(0.5e-4)
    assert float(ppo.learning_rate(0.75e9, paper)) == pytest.approx(1.5e-4)
    assert float(ppo.learning_rate(3e9, paper)) == pytest.approx(0.5e-4)
    # The optimizer's first Adam step moves each parameter by lr (|m / sqrt(v)| = 1).
    small = dataclasses.replace(paper, num_envs=4, rollout_steps=4, minibatch_size=4)
    opt = ppo.make_optimizer(small)
    params = {"w": jnp.array([1.0, -2.0])}
    grads = {"w": jnp.array([0.1, -0.3])}
    updates, _ = opt.update(grads, opt.init(params), params)
    np.testing.assert_allclose(np.abs(updates["w"]), 2.5e-4, rtol=1e-3)


def test_paper_preset_is_spec_section_1():
    p = cfg.PRESETS["paper"]
    assert (p.num_envs, p.rollout_steps, p.batch_size) == (24, 2048, 49152)
    assert (p.num_epochs, p.minibatch_size) == (10, 512)
    assert (p.gamma, p.gae_lambda, p.clip_eps, p.clip_value) == (0.995, 0.95, 0.2, 0.2)
    assert (p.ent_coef, p.vf_coef, p.max_grad_norm, p.adam_eps) == (
        0.01,
        0.5,
        0.5,
        1e-5,
    )
    assert (p.lr_start, p.lr_end, p.lr_horizon) == (2.5e-4, 0.5e-4, 1.5e9)
    assert p.trunk == (300, 600, 600) and p.value_layers == (600,)
    assert p.normalize_advantage and p.reward_scale == 1.0 and p.log_std_init == 0.0
    assert p.eval_every == 240_000
    # --envs N keeps the rollout of 49,152 samples.
    assert cfg.preset("paper", num_envs=2048).rollout_steps == 24
    with pytest.raises(ValueError, match="divide"):
        cfg.preset("paper", num_envs=1000)
    with pytest.raises(ValueError, match="unknown preset"):
        cfg.preset("huge")
    with pytest.raises(ValueError, match="unknown config field"):
        cfg.preset("cpu", nonsense=1)
    with pytest.raises(ValueError, match="num_envs"):
        cfg.preset("cpu", num_envs=0).validate()
    with pytest.raises(ValueError, match="divide over the 3 devices"):
        cfg.preset("tiny").validate(num_devices=3)
    with pytest.raises(ValueError, match="gamma must be a number"):
        cfg.preset("tiny", gamma="abc").validate()
    with pytest.raises(ValueError, match="clip_value"):
        cfg.preset("tiny", clip_value="x").validate()
    with pytest.raises(ValueError, match="int32"):
        cfg.preset("paper", total_steps=3_000_000_000).validate()


def test_config_round_trips_through_json():
    c = cfg.preset("paper", num_envs=2048, seed=3)
    assert cfg.TrainConfig.from_json(c.to_json()) == c


def test_minibatch_step_reduces_the_loss_on_a_fixed_batch():
    from a4wd_jax.networks import ActorCritic

    config = cfg.preset("tiny", num_envs=4, rollout_steps=8, minibatch_size=32)
    model = ActorCritic(action_size=2, trunk=(16,), value_layers=(16,))
    key = jax.random.PRNGKey(0)
    params = model.init(key, jnp.zeros((1, 3)))
    k = jax.random.split(key, 4)
    batch = ppo.Batch(
        obs=jax.random.normal(k[0], (32, 3)),
        action=jax.random.normal(k[1], (32, 2)),
        log_prob=jnp.full(32, -2.0),
        value=jnp.zeros(32),
        advantage=jax.random.normal(k[2], (32,)),
        returns=jax.random.normal(k[3], (32,)),
    )
    opt = ppo.make_optimizer(config)
    state = opt.init(params)
    first, _ = ppo.loss_fn(params, model.apply, batch, config, key)
    step = jax.jit(
        lambda p, o: ppo.minibatch_step(p, o, batch, model.apply, opt, config, key)
    )
    for _ in range(20):
        params, state, metrics = step(params, state)
    last, _ = ppo.loss_fn(params, model.apply, batch, config, key)
    assert float(last) < float(first)
    assert np.isfinite(float(metrics["grad_norm"]))


def test_every_preset_sends_sb3s_clipped_action_by_default():
    for name, p in cfg.PRESETS.items():
        assert p.policy_dist == "clipped_gaussian" and not p.normalize_obs, name
    with pytest.raises(ValueError, match="unknown policy_dist 'gamma'"):
        cfg.preset("cpu", policy_dist="gamma").validate()
    with pytest.raises(ValueError, match="normalize_obs must be true or false"):
        cfg.preset("cpu", normalize_obs="yes").validate()
    for kind in ("tanh_gaussian", "beta", "unclipped_gaussian"):
        c = cfg.preset("cpu", policy_dist=kind, normalize_obs=True).validate()
        assert cfg.TrainConfig.from_json(c.to_json()) == c
