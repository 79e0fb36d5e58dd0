"""Stable-Baselines3 adapter: the racing env as an SB3 ``VecEnv``, and SB3's PPO set up
as a :class:`~a4wd_jax.config.TrainConfig` says (the study's trainer, for comparison).

SB3 cannot take a gymnasium ``VectorEnv``: it wants its own ``VecEnv`` (auto-reset in
the step; ``dones = terminated | truncated``; the finished episode's last observation
in ``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` so
that PPO bootstraps the time limit). `make_vec_env` wraps :class:`a4wd_jax.gym.
RacingVectorEnv` (all envs in one compiled call) that way; `make_ppo` builds
``stable_baselines3.PPO`` with the config's hyperparameters and the same shared-trunk
network as :class:`a4wd_jax.networks.ActorCritic` (a features extractor of the trunk's
ReLU layers, an empty policy branch, the value branch's own layers).

Optional: ``pip install torch stable-baselines3`` (on a CPU-only machine take
PyTorch's CPU build, e.g. ``pip install torch --index-url
https://download.pytorch.org/whl/cpu``; the plain wheel pulls several GB of CUDA).
Nothing else in the package imports this module. SB3 clips the sampled action to the
action box before ``env.step`` (``collect_rollouts``), as our ``clipped_gaussian``
trainer does.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np

from a4wd_jax import track as trk
from a4wd_jax.config import TrainConfig


def step_infos(
    done: np.ndarray,
    truncated: np.ndarray,
    final_obs: np.ndarray,
    lap_time: np.ndarray,
) -> list[dict[str, Any]]:
    """SB3's per-env ``infos`` of one step of the auto-resetting vector env.

    Args:
      done: [N] bool, the episode ended in this step (terminated or truncated).
      truncated: [N] bool, it ended by the time limit.
      final_obs: [N, obs] the ended episodes' last observations.
      lap_time: [N] [s] the finished laps' times, NaN elsewhere.
    Returns: N dicts; where ``done``: ``terminal_observation`` and
      ``TimeLimit.truncated`` (SB3's keys); where a lap was finished: ``lap_time``.
    """
    done = np.asarray(done, bool)
    truncated = np.asarray(truncated, bool)
    if truncated.shape != done.shape or np.any(truncated & ~done):
        raise ValueError("truncated must have done's shape and imply done")
    infos: list[dict[str, Any]] = [{} for _ in range(done.shape[0])]
    for i in np.flatnonzero(done):
        infos[i]["terminal_observation"] = np.asarray(final_obs[i])
        infos[i]["TimeLimit.truncated"] = bool(truncated[i])
    for i in np.flatnonzero(np.isfinite(lap_time)):
        infos[i]["lap_time"] = float(lap_time[i])
    return infos


@functools.cache
def _vec_env_class():
    from stable_baselines3.common.vec_env import VecEnv

    from a4wd_jax.gym import RacingVectorEnv

    class RacingSB3VecEnv(VecEnv):
        """``num_envs`` racing envs in one compiled call, SB3's ``VecEnv`` API."""

        def __init__(self, num_envs, car, track, reward_scale=1.0, **overrides):
            self.vector = RacingVectorEnv(num_envs, car, track, **overrides)
            self.reward_scale = float(reward_scale)
            self.action_names = self.vector.action_names
            super().__init__(
                num_envs,
                self.vector.single_observation_space,
                self.vector.single_action_space,
            )
            self._actions: np.ndarray | None = None

        def reset(self):
            seed = self._seeds[0] if self._seeds else None
            obs, _ = self.vector.reset(seed=seed)
            self._reset_seeds()
            self._reset_options()
            return np.array(obs)

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = np.asarray(actions, np.float32)

        def step_wait(self):
            if self._actions is None:
                raise RuntimeError("step_async() must come before step_wait()")
            obs, reward, terminated, truncated, info = self.vector.step(self._actions)
            self._actions = None
            done = terminated | truncated
            infos = step_infos(done, truncated, info["final_obs"], info["lap_time"])
            reward = np.array(reward, np.float32) * np.float32(self.reward_scale)
            # Writable copies: torch warns on (and may write to) read-only arrays.
            return np.array(obs), reward, done, infos

        def close(self) -> None:
            pass

        def _targets(self, indices) -> list:
            # One gymnasium vector env stands for every index (its render_mode,
            # action_names, car and the JAX env as .env).
            return [self.vector for _ in self._get_indices(indices)]

        def get_attr(self, attr_name: str, indices=None) -> list:
            return [getattr(e, attr_name) for e in self._targets(indices)]

        def set_attr(self, attr_name: str, value, indices=None) -> None:
            raise AttributeError(
                f"the racing envs share one compiled env; cannot set {attr_name!r} "
                "per env (make a new adapter with the option instead)"
            )

        def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list:
            return [
                getattr(e, method_name)(*args, **kwargs) for e in self._targets(indices)
            ]

        def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
            return [False for _ in self._get_indices(indices)]

    return RacingSB3VecEnv


def make_vec_env(
    num_envs: int,
    car: str = "active",
    track: str | Path | trk.Track = "brondehach",
    reward_scale: float = 1.0,
    **overrides: Any,
):
    """An SB3 ``VecEnv`` of ``num_envs`` racing envs (``overrides``: `env.make_env`'s).

    ``reward_scale`` multiplies the rewards the learner sees (the ``cpu`` preset's
    0.1); wrap in SB3's ``VecMonitor`` for episode returns and lengths in its logs.
    """
    return _vec_env_class()(
        num_envs, car, track, reward_scale=reward_scale, **overrides
    )


def env_from_config(config: TrainConfig):
    """`make_vec_env` with a training config's env settings and env count."""
    return make_vec_env(
        config.num_envs,
        car=config.car,
        track=config.track,
        reward_scale=config.reward_scale,
        skid_factor=config.skid_factor,
        start=config.start,
        finish_distance=config.finish_distance,
        time_limit=config.time_limit,
    )


@functools.cache
def _trunk_class():
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class SharedTrunk(BaseFeaturesExtractor):
        """The actor-critic's shared ReLU trunk (``TrainConfig.trunk``) as SB3's
        features extractor; SB3 initialises it orthogonally with gain sqrt(2)."""

        def __init__(self, observation_space, widths=(300, 600, 600)):
            super().__init__(observation_space, features_dim=int(widths[-1]))
            sizes = [int(np.prod(observation_space.shape)), *map(int, widths)]
            layers: list = []
            for a, b in zip(sizes[:-1], sizes[1:], strict=True):
                layers += [torch.nn.Linear(a, b), torch.nn.ReLU()]
            self.net = torch.nn.Sequential(*layers)

        def forward(self, observations):
            return self.net(observations)

    return SharedTrunk


def policy_kwargs(config: TrainConfig) -> dict[str, Any]:
    """SB3 ``policy_kwargs`` for the config's network (shared trunk + value branch)."""
    import torch

    return {
        "features_extractor_class": _trunk_class(),
        "features_extractor_kwargs": {"widths": tuple(config.trunk)},
        "share_features_extractor": True,
        "net_arch": {"pi": [], "vf": list(config.value_layers)},
        "activation_fn": torch.nn.ReLU,
        "log_std_init": config.log_std_init,
    }


def ppo_kwargs(config: TrainConfig, total_timesteps: int) -> dict[str, Any]:
    """SB3 ``PPO`` arguments for the config's hyperparameters.

    The learning rate follows :func:`a4wd_jax.ppo.learning_rate` over the config's
    ``lr_horizon``: SB3 passes the remaining fraction of ``total_timesteps`` (updated
    after each rollout, as our trainer's schedule assumes), turned back into env steps.
    Raises ValueError for settings SB3's PPO has no counterpart of.
    """
    if config.policy_dist != "clipped_gaussian":
        raise ValueError(
            f"policy_dist={config.policy_dist!r}: SB3's PPO is the clipped Gaussian "
            "(policy_dist='clipped_gaussian') only"
        )
    if config.normalize_obs:
        raise ValueError(
            "normalize_obs: wrap the env in SB3's VecNormalize(norm_reward=False) "
            "instead"
        )
    if config.batch_size % config.minibatch_size:
        raise ValueError(
            f"minibatch_size {config.minibatch_size} does not divide the rollout's "
            f"{config.batch_size} samples"
        )

    def schedule(progress_remaining: float) -> float:
        done = (1.0 - progress_remaining) * total_timesteps
        remaining = min(max(1.0 - done / config.lr_horizon, 0.0), 1.0)
        return config.lr_end + (config.lr_start - config.lr_end) * remaining

    return {
        "n_steps": config.rollout_steps,
        "batch_size": config.minibatch_size,
        "n_epochs": config.num_epochs,
        "gamma": config.gamma,
        "gae_lambda": config.gae_lambda,
        "clip_range": config.clip_eps,
        "clip_range_vf": config.clip_value,
        "ent_coef": config.ent_coef,
        "vf_coef": config.vf_coef,
        "max_grad_norm": config.max_grad_norm,
        "normalize_advantage": config.normalize_advantage,
        "learning_rate": schedule,
        "seed": config.seed,
    }


def make_ppo(config: TrainConfig, total_timesteps: int, env=None, **kwargs: Any):
    """``stable_baselines3.PPO`` on our env with the config's settings and network.

    Adam's eps is the config's ``adam_eps``. ``kwargs`` go to ``PPO`` (e.g.
    ``verbose=1``, ``device="cpu"``; ``policy_kwargs`` update ours).
    """
    from stable_baselines3 import PPO

    pk = policy_kwargs(config)
    pk["optimizer_kwargs"] = {"eps": config.adam_eps}
    pk.update(kwargs.pop("policy_kwargs", {}))
    return PPO(
        "MlpPolicy",
        env if env is not None else env_from_config(config),
        policy_kwargs=pk,
        **ppo_kwargs(config, total_timesteps),
        **kwargs,
    )
