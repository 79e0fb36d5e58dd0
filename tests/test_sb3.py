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


def test_ppo_kwargs_are_the_configs():
    c = cfg.preset("paper")
    kw = sb3.ppo_kwargs(c)
    assert (kw["n_steps"], kw["batch_size"], kw["n_epochs"]) == (2048, 512, 10)
    assert (kw["gamma"], kw["gae_lambda"]) == (0.995, 0.95)
    assert (kw["clip_range"], kw["clip_range_vf"], kw["ent_coef"]) == (0.2, 0.2, 0.01)
    assert (kw["vf_coef"], kw["max_grad_norm"]) == (0.5, 0.5)
    assert sb3.ppo_kwargs(cfg.preset("cpu"))["clip_range_vf"] is None
    assert kw["learning_rate"] == 2.5e-4  # the start; the schedule is make_ppo's
    with pytest.raises(ValueError, match="clipped Gaussian"):
        sb3.ppo_kwargs(cfg.preset("cpu", policy_dist="beta"))
    with pytest.raises(ValueError, match="VecNormalize"):
        sb3.ppo_kwargs(cfg.preset("cpu", normalize_obs=True))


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
        assert obs.flags.writeable and reward.flags.writeable  # SB3 adds V in place
    for k in range(3):
        assert infos[k]["TimeLimit.truncated"] is True
        np.testing.assert_array_equal(
            infos[k]["terminal_observation"], r_info["final_obs"][k]
        )
    assert venv.get_attr("action_names") == [("steer", "pedal")] * 3
    assert venv.get_attr("observation_space", [1])[0].shape == (28,)
    with pytest.raises(ValueError, match="all of them"):
        venv.env_method("reset", indices=[0])
    assert venv.env_is_wrapped(object) == [False] * 3
    with pytest.raises(AttributeError, match="share one compiled env"):
        venv.set_attr("car", "active")


def test_sb3_network_is_ours_and_ppo_learns_at_our_rate():
    pytest.importorskip("stable_baselines3", reason="SB3 is in the bench extra")
    import jax
    import torch

    from a4wd_jax import networks

    # A schedule that moves within the run (tiny's is flat) and a non-default eps.
    c = cfg.preset(
        "tiny",
        time_limit=1.0,
        lr_start=1e-3,
        lr_end=1e-4,
        lr_horizon=1024.0,
        adam_eps=1e-7,
        log_std_init=-0.5,
    )
    model = sb3.make_ppo(c, device="cpu")
    policy = model.policy
    theirs = sum(p.numel() for p in policy.parameters())
    flax_model = networks.ActorCritic(
        action_size=5, trunk=c.trunk, value_layers=c.value_layers
    )
    params = flax_model.init(jax.random.PRNGKey(0), np.zeros((1, 28), np.float32))
    ours = sum(x.size for x in jax.tree_util.tree_leaves(params))
    # By hand for the tiny preset (28 -> 32 -> 32 trunk, 5 actions, 32 value):
    by_hand = (28 * 32 + 32) + (32 * 32 + 32) + (32 * 5 + 5) + 5 + (32 * 32 + 32) + 33
    assert theirs == ours == by_hand
    assert len(policy.mlp_extractor.policy_net) == 0
    assert isinstance(policy.mlp_extractor.value_net[1], torch.nn.ReLU)
    # Orthogonal weights: every singular value equals the gain (sqrt 2 hidden,
    # 0.01 policy head, 1 value head), as networks.ActorCritic's.
    gains = {
        "trunk": (policy.features_extractor.net[0].weight, math.sqrt(2)),
        "value layer": (policy.mlp_extractor.value_net[0].weight, math.sqrt(2)),
        "policy head": (policy.action_net.weight, 0.01),
        "value head": (policy.value_net.weight, 1.0),
    }
    for name, (w, gain) in gains.items():
        sv = torch.linalg.svdvals(w.detach()).numpy()
        np.testing.assert_allclose(sv, gain, rtol=1e-4, err_msg=name)
    np.testing.assert_allclose(policy.log_std.detach().numpy(), -0.5)
    assert policy.optimizer.param_groups[0]["eps"] == 1e-7
    # Two learn calls of one rollout each (8 envs x 16 steps = 128 env steps):
    # update k runs at the rate of (k + 1) rollouts done, by hand
    # 1e-4 + 9e-4 * (1 - 256 / 1024) = 7.75e-4 for the second.
    model.learn(c.batch_size)
    model.learn(c.batch_size, reset_num_timesteps=False)
    assert model.num_timesteps == 2 * c.batch_size
    assert policy.optimizer.param_groups[0]["lr"] == pytest.approx(7.75e-4)
