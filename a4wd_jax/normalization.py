"""Observation normalisation as Stable-Baselines3's ``VecNormalize`` (observations).

SB3 (``common/running_mean_std.py``, ``common/vec_env/vec_normalize.py``) keeps a
running mean and variance of the observations, initialised to mean 0, variance 1 and a
count of ``epsilon = 1e-4``, merges each batch with the parallel algorithm of Chan,
Golub and LeVeque (1979), and feeds the policy ``clip((obs - mean) / sqrt(var + 1e-8),
-10, 10)``. Rewards are not normalised here (the ``cpu`` preset scales them instead).

How the trainer uses it (:mod:`a4wd_jax.ppo`): in every rollout step the statistics
are first updated with the batch of observations the policy is about to act on, then
that batch is normalised (SB3 updates in ``step_wait`` and normalises what it returns),
and the rollout buffer holds the normalised observations, so the update trains on
exactly what the policy saw. The statistics change only in rollouts: the staggering
warm-up and evaluation laps use them frozen. The batch mean and variance are taken
over the whole env axis, which under ``jit`` with sharded envs is a reduction over all
devices, so every device holds the same statistics. They are part of the training
state (checkpoint) and of every policy export (:mod:`a4wd_jax.checkpoint`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from a4wd_jax.pytree import pytree_dataclass

INIT_COUNT = 1e-4  # SB3 RunningMeanStd(epsilon=1e-4)
VAR_EPS = 1e-8  # SB3 VecNormalize(epsilon=1e-8)
CLIP_OBS = 10.0  # SB3 VecNormalize(clip_obs=10.0)


@pytree_dataclass
class RunningStats:
    """Running mean and variance of observations (``[obs]`` each) and their count."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array  # [] int32, observations merged (the prior's 1e-4 not included)


def init(size: int) -> RunningStats:
    return RunningStats(
        mean=jnp.zeros((size,), jnp.float32),
        var=jnp.ones((size,), jnp.float32),
        count=jnp.asarray(0, jnp.int32),
    )


def weight(stats: RunningStats) -> jax.Array:
    """[] float32 weight of the statistics: the count plus SB3's prior of 1e-4.

    The count itself is an integer: a float32 count stops growing once its spacing
    exceeds the batch (24 samples per step at 2^29 in the paper preset).
    """
    return stats.count.astype(jnp.float32) + INIT_COUNT


def update(stats: RunningStats, batch: jax.Array) -> RunningStats:
    """Merge a batch ``[N, obs]`` into the statistics (population variance, ddof 0)."""
    batch = batch.astype(jnp.float32)
    b_mean = jnp.mean(batch, axis=0)
    b_var = jnp.var(batch, axis=0)
    b_count = jnp.asarray(batch.shape[0], jnp.float32)
    delta = b_mean - stats.mean
    w = weight(stats)
    total = w + b_count
    mean = stats.mean + delta * (b_count / total)
    m2 = stats.var * w + b_var * b_count + delta * delta * (w * b_count / total)
    return RunningStats(mean=mean, var=m2 / total, count=stats.count + batch.shape[0])


def normalize(stats: RunningStats, obs: jax.Array) -> jax.Array:
    """``clip((obs - mean) / sqrt(var + 1e-8), -10, 10)`` (any leading axes)."""
    z = (obs - stats.mean) / jnp.sqrt(stats.var + VAR_EPS)
    return jnp.clip(z, -CLIP_OBS, CLIP_OBS).astype(obs.dtype)
