"""gymnasium adapters: check_env on the single env, the batched vector env."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from a4wd_jax import gym as agym


def test_check_env_passes():
    env = agym.make(time_limit=1.0)
    with warnings.catch_warnings():
        # The observation box is unbounded on purpose (episode distance, speeds).
        warnings.simplefilter("ignore", UserWarning)
        check_env(env, skip_render_check=True)
    assert env.action_space.shape == (5,)
    assert env.observation_space.shape == (28,)


def test_single_env_episode_ends_by_truncation():
    env = agym.make("passive", time_limit=0.25)  # 5 agent steps
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and obs.shape == (28,)
    assert "lap_time" not in info and "gear" in info
    for i in range(5):
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.3]))
        assert isinstance(reward, float)
        assert not terminated
        assert truncated == (i == 4)
    with pytest.raises(ValueError, match="unknown environment option"):
        agym.make(bogus=1)


def test_vector_env_one_compiled_step_same_step_reset():
    venv = agym.make_vec(3, time_limit=0.25)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (3, 28) and obs.dtype == np.float32
    assert venv.action_space.shape == (3, 5)
    act = np.tile(np.array([0.0, 0.5, 0.5, 0.5, 0.5], np.float32), (3, 1))
    for i in range(5):
        obs, rew, term, trunc, info = venv.step(act)
        assert rew.shape == (3,) and term.dtype == bool and trunc.dtype == bool
        assert not term.any()
        np.testing.assert_array_equal(trunc, np.full(3, i == 4))
    # Same-step reset: obs is the new episode's first, final_obs the old last.
    assert info["_final_obs"].all()
    assert info["final_obs"].shape == (3, 28)
    assert np.all(info["final_obs"][:, 21] > 0.0)
    np.testing.assert_array_equal(obs[:, 21], 0.0)
    # All envs stepped by one compiled function, compiled once.
    assert venv._step._cache_size() == 1
    with pytest.raises(ValueError, match="num_envs"):
        agym.make_vec(0)
