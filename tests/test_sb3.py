"""The Stable-Baselines3 adapter (a4wd_jax.sb3): SB3's infos, PPO arguments, and,
where SB3 and PyTorch are installed (the bench extra), the VecEnv and the network."""

from __future__ import annotations

import math

import numpy as np
import pytest

from a4wd_jax import config as cfg
from a4wd_jax import sb3


def test_step_infos_follow_sb3_conventions():
    # Three envs: 0 crashed (terminated), 1 still running with a finite lap time
    # (passed on whatever the flags), 2 hit the time limit (truncated).
    done = np.array([True, False, True])
    truncated = np.array([False, False, True])
    final_obs = np.arange(6, dtype=np.float32).reshape(3, 2)
    lap_time = np.array([np.nan, 90.5, np.nan])
    infos = sb3.step_infos(done, truncated, final_obs, lap_time)
    assert infos[0].keys() == {"terminal_observation", "TimeLimit.truncated"}
    np.testing.assert_array_equal(infos[0]["terminal_observation"], [0.0, 1.0])
    assert infos[0]["TimeLimit.truncated"] is False
    assert infos[1] == {"lap_time": 90.5}
    np.testing.assert_array_equal(infos[2]["terminal_observation"], [4.0, 5.0])
    assert infos[2]["TimeLimit.truncated"] is True
    with pytest.raises(ValueError, match="imply done"):
        sb3.step_infos(np.array([False]), np.array([True]), final_obs[:1], lap_time[:1])


def test_ppo_kwargs_are_the_configs_and_the_schedule_is_ours():
    from a4wd_jax.ppo import learning_rate

    c = cfg.preset("paper")
    total = 3_000_000_000
    kw = sb3.ppo_kwargs(c, total)
    assert (kw["n_steps"], kw["batch_size"], kw["n_epochs"]) == (2048, 512, 10)
    assert (kw["gamma"], kw["gae_lambda"]) == (0.995, 0.95)
    assert (kw["clip_range"], kw["clip_range_vf"], kw["ent_coef"]) == (0.2, 0.2, 0.01)
    assert (kw["vf_coef"], kw["max_grad_norm"]) == (0.5, 0.5)
    # SB3 passes the remaining fraction of total_timesteps; by hand: at the start
    # 2.5e-4, half-way through the horizon 1.5e-4, past it 0.5e-4.
    lr = kw["learning_rate"]
    assert lr(1.0) == pytest.approx(2.5e-4)
    assert lr(1.0 - 0.75e9 / total) == pytest.approx(1.5e-4)
    assert lr(0.2) == pytest.approx(0.5e-4)
    for done in (49_152, 1e8, 1.2e9):
        want = float(learning_rate(done, c))
        assert lr(1.0 - done / total) == pytest.approx(want, rel=1e-6)
    with pytest.raises(ValueError, match="clipped Gaussian"):
        sb3.ppo_kwargs(cfg.preset("cpu", policy_dist="beta"), total)
    with pytest.raises(ValueError, match="VecNormalize"):
        sb3.ppo_kwargs(cfg.preset("cpu", normalize_obs=True), total)


def test_vec_env_matches_the_gymnasium_vector_env():
    pytest.importorskip("stable_baselines3", reason="SB3 is in the bench extra")
    from a4wd_jax import gym as agym

    venv = sb3.make_vec_env(3, "passive", time_limit=0.25, reward_scale=0.1)  # 5 steps
    ref = agym.make_vec(3, "passive", time_limit=0.25)
    venv.seed(7)
    obs = venv.reset()
    ref_obs, _ = ref.reset(seed=7)
    np.testing.assert_array_equal(obs, ref_obs)
    assert obs.flags.writeable
    actions = np.tile(np.array([[0.1, 0.8]], np.float32), (3, 1))
    for i in range(5):
        obs, reward, done, infos = venv.step(actions)
        r_obs, r_reward, r_term, r_trunc, r_info = ref.step(actions)
        np.testing.assert_allclose(reward, 0.1 * r_reward, rtol=1e-6)
        np.testing.assert_array_equal(done, r_term | r_trunc)
        np.testing.assert_array_equal(obs, r_obs)
        assert done.all() == (i == 4)
    for k in range(3):
        assert infos[k]["TimeLimit.truncated"] is True
        np.testing.assert_array_equal(
            infos[k]["terminal_observation"], r_info["final_obs"][k]
        )
    assert venv.get_attr("action_names") == [("steer", "pedal")] * 3
    assert venv.env_is_wrapped(object) == [False] * 3
    with pytest.raises(AttributeError, match="share one compiled env"):
        venv.set_attr("car", "active")


def test_sb3_network_is_ours_and_ppo_learns():
    pytest.importorskip("stable_baselines3", reason="SB3 is in the bench extra")
    import jax
    import torch

    from a4wd_jax import networks

    c = cfg.preset("tiny", time_limit=1.0)
    model = sb3.make_ppo(c, 2 * c.batch_size, device="cpu")
    theirs = sum(p.numel() for p in model.policy.parameters())
    flax_model = networks.ActorCritic(
        action_size=5, trunk=c.trunk, value_layers=c.value_layers
    )
    params = flax_model.init(jax.random.PRNGKey(0), np.zeros((1, 28), np.float32))
    ours = sum(x.size for x in jax.tree_util.tree_leaves(params))
    # By hand for the tiny preset (28 -> 32 -> 32 trunk, 5 actions, 32 value):
    by_hand = (28 * 32 + 32) + (32 * 32 + 32) + (32 * 5 + 5) + 5 + (32 * 32 + 32) + 33
    assert theirs == ours == by_hand
    assert isinstance(model.policy.mlp_extractor.value_net[1], torch.nn.ReLU)
    opt = model.policy.optimizer
    assert math.isclose(opt.defaults["eps"], 1e-5)
    model.learn(2 * c.batch_size)
    assert model.num_timesteps == 2 * c.batch_size
