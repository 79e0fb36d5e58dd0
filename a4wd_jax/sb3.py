"""Stable-Baselines3 adapter: the racing env as an SB3 ``VecEnv``, and SB3's PPO set up
as a :class:`~a4wd_jax.config.TrainConfig` says (the study's trainer, for comparison).

SB3 cannot take a gymnasium ``VectorEnv``: it wants its own ``VecEnv`` (auto-reset in
the step; ``dones = terminated | truncated``; the finished episode's last observation
in ``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` so
that PPO bootstraps the time limit). `make_vec_env` wraps :class:`a4wd_jax.gym.
RacingVectorEnv` (all envs in one compiled call) that way; `make_ppo` builds
``stable_baselines3.PPO`` with the config's hyperparameters, our learning-rate
schedule and the same shared-trunk network as :class:`a4wd_jax.networks.ActorCritic`
(a features extractor of the trunk's ReLU layers, an empty policy branch, the value
branch's own layers).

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
from a4wd_jax.gym import RacingVectorEnv
from a4wd_jax.ppo import learning_rate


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
    from stable_baselines3.common.vec_env import VecEnv  # optional: extra 'bench'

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
            # One JAX key stream for all envs: the first env's seed restarts it
            # (SB3's per-env seeds are seed + i); reset options are not used.
            self._actions = None
            obs, _ = self.vector.reset(seed=self._seeds[0])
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

        def get_attr(self, attr_name: str, indices=None) -> list:
            # One gymnasium vector env stands for every index (its render_mode,
            # action_names, car, the JAX env as .env); the spaces are one env's.
            single = {
                "observation_space": "single_observation_space",
                "action_space": "single_action_space",
            }
            value = getattr(self.vector, single.get(attr_name, attr_name))
            return [value for _ in self._get_indices(indices)]

        def set_attr(self, attr_name: str, value, indices=None) -> None:
            raise AttributeError(
                f"the racing envs share one compiled env; cannot set {attr_name!r} "
                "per env (make a new adapter with the option instead)"
            )

        def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list:
            targets = list(self._get_indices(indices))
            if targets != list(range(self.num_envs)):
                raise ValueError(
                    "the racing envs share one compiled env: env_method applies to "
                    "all of them (indices=None)"
                )
            result = getattr(self.vector, method_name)(*args, **kwargs)
            return [result for _ in targets]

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
    0.1); SB3's ``VecMonitor`` around it logs episode returns in those units. Envs
    start together (the trainer's ``stagger_steps`` has no counterpart here).
    """
    return _vec_env_class()(
        num_envs, car, track, reward_scale=reward_scale, **overrides
    )


def env_from_config(config: TrainConfig):
    """`make_vec_env` with a training config's env settings and env count."""
    return make_vec_env(
        config.num_envs, reward_scale=config.reward_scale, **config.env_options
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
        **({"full_std": config.full_std} if config.use_sde else {}),
    }


def ppo_kwargs(config: TrainConfig) -> dict[str, Any]:
    """SB3 ``PPO`` arguments for the config's hyperparameters (the learning rate's
    schedule: `make_ppo`). Raises ValueError for settings SB3's PPO has no
    counterpart of."""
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
    if config.std_head != "parameter" or config.std_cap_start:
        raise ValueError(
            "std_head='network' and the std ceiling (std_cap_*) have no counterpart "
            "in SB3's PPO"
        )
    if config.use_sde and config.learn_features:
        raise ValueError(
            "learn_features: SB3's ActorCriticPolicy always detaches the gSDE "
            "features (learn_features=False)"
        )
    if config.batch_size % config.minibatch_size:
        raise ValueError(
            f"minibatch_size {config.minibatch_size} does not divide the rollout's "
            f"{config.batch_size} samples"
        )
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
        "learning_rate": config.lr_start,
        "seed": config.seed,
        "use_sde": config.use_sde,
        "sde_sample_freq": config.sde_sample_freq,
    }


@functools.cache
def _ppo_class():
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import update_learning_rate

    class ConfigPPO(PPO):
        """SB3's PPO whose learning rate is our trainer's (`a4wd_jax.ppo.
        learning_rate` of the env steps done), whatever ``learn``'s total: SB3's
        own schedules see only the remaining fraction of the current ``learn`` call.
        SB3 sets the rate after collecting a rollout, when ``num_timesteps`` is
        (k + 1) rollouts for update k, as our trainer's optimizer assumes."""

        def __init__(self, *args, config: TrainConfig, **kwargs):
            self.a4wd_config = config
            super().__init__(*args, **kwargs)

        def _update_learning_rate(self, optimizers) -> None:
            lr = float(learning_rate(self.num_timesteps, self.a4wd_config))
            self.logger.record("train/learning_rate", lr)
            for opt in optimizers if isinstance(optimizers, list) else [optimizers]:
                update_learning_rate(opt, lr)

    return ConfigPPO


def make_ppo(config: TrainConfig, env=None, **kwargs: Any):
    """SB3's ``PPO`` on our env (``env`` or `env_from_config`) with the config's
    hyperparameters, network, Adam eps and learning-rate schedule.

    ``kwargs`` go to ``PPO`` and override ours (e.g. ``verbose=1``, ``device="cpu"``;
    ``policy_kwargs`` update ours).
    """
    pk = policy_kwargs(config)
    pk["optimizer_kwargs"] = {"eps": config.adam_eps}
    pk.update(kwargs.pop("policy_kwargs", {}))
    return _ppo_class()(
        "MlpPolicy",
        env if env is not None else env_from_config(config),
        config=config,
        **{**ppo_kwargs(config), "policy_kwargs": pk, **kwargs},
    )
