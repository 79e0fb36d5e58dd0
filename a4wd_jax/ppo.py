"""PPO with Stable-Baselines3's semantics: small pure functions, one compiled loop.

The study trained with SB3's PPO; this module reproduces its algorithm (SB3
``PPO.train``, ``RolloutBuffer.compute_returns_and_advantage``, ``OnPolicyAlgorithm``):
SB3's action path (:mod:`a4wd_jax.distributions`), optional observation normalisation
(:mod:`a4wd_jax.normalization`), time-limit bootstrapping, GAE(lambda), the clipped
policy and value losses, the entropy bonus, gradient-norm clipping, Adam and SB3's
linear learning rate. Main names: `compute_gae`, `loss_fn`, `update`, `rollout`,
`TrainState`, `Warmup` (the stagger), and `make_iteration`, which builds one
iteration (rollout of all envs, GAE, every epoch and minibatch) as a function of
the training state, for the trainer to scan over several iterations inside one
``jit``. Shapes: ``[T, B]``
for time x envs in the rollout, ``[N]`` for flattened samples.

Details: docs/training.md, "Algorithm" and "Action path".
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax

from a4wd_jax import distributions as dist
from a4wd_jax import networks
from a4wd_jax import normalization as obs_norm
from a4wd_jax.pytree import pytree_dataclass

Identity = Callable[[Any], Any]


def _identity(x):
    return x


@pytree_dataclass
class Transition:
    """One rollout step of every env, ``[B, ...]`` (``[T, B, ...]`` stacked)."""

    obs: jax.Array  # [B, obs] observation the action was chosen on (normalised)
    action: jax.Array  # [B, A] the stored sample (distributions.sample)
    log_prob: jax.Array  # [B] log pi(action | obs) under the rollout policy
    value: jax.Array  # [B] V(obs) under the rollout policy
    reward: jax.Array  # [B] scaled env reward, truncation bootstrap added
    done: jax.Array  # [B] 1.0 where the episode ended (terminated or truncated)
    env_reward: jax.Array  # [B] the env's own reward, for logging


@pytree_dataclass
class Batch:
    """Flattened samples for the update, ``[N, ...]``."""

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    advantage: jax.Array
    returns: jax.Array


def learning_rate(env_steps: jax.Array, config) -> jax.Array:
    """SB3-style linear schedule from ``lr_start`` to ``lr_end`` over ``lr_horizon``.

    Args:
      env_steps: env steps done before the current iteration.
      config: needs ``lr_start``, ``lr_end``, ``lr_steps`` (``lr_horizon``, or the
        run's ``total_steps`` where that is 0).
    """
    remaining = jnp.clip(1.0 - env_steps / config.lr_steps, 0.0, 1.0)
    return config.lr_end + (config.lr_start - config.lr_end) * remaining


def std_cap(env_steps: jax.Array, config) -> jax.Array:
    """[-] the ceiling on the Gaussian's std after ``env_steps``: linear from
    ``std_cap_start`` to ``std_cap_end`` over ``std_cap_steps``, then constant
    (``inf`` where no ceiling is set)."""
    if not config.std_cap_start:
        return jnp.asarray(jnp.inf, jnp.float32)
    progress = jnp.clip(env_steps / config.std_cap_steps, 0.0, 1.0)
    start, end = config.std_cap_start, config.std_cap_end
    return jnp.asarray(start + (end - start) * progress, jnp.float32)


def with_std_cap(apply_fn, cap: jax.Array, config):
    """``apply_fn`` whose Gaussian log-std half is at most ``log(cap)``.

    The ceiling is constant within an iteration (the rollout and the update see the
    same distribution, so the probability ratio stays exact); where it binds, the
    log-std's gradient is zero and the spread follows the schedule. Identity where
    no ceiling is set.
    """
    if not config.std_cap_start:
        return apply_fn
    log_cap = jnp.log(cap)

    def apply(params, obs, **kwargs):
        out = apply_fn(params, obs, **kwargs)
        mean, log_std = dist.split_head(out[0])
        head = jnp.concatenate([mean, jnp.minimum(log_std, log_cap)], -1)
        return (head, *out[1:])

    return apply


def make_optimizer(config) -> optax.GradientTransformation:
    """Global-norm clipping, then Adam whose rate follows :func:`learning_rate`.

    The optimizer's step count is turned into env steps done before the current
    iteration, so the rate is constant within an iteration (SB3).
    """
    updates_per_iteration = config.num_epochs * config.num_minibatches

    def schedule(count):
        # SB3 updates its progress after collecting the rollout and before training
        # on it: iteration k trains at the rate of (k + 1) rollouts done.
        iterations_done = count // updates_per_iteration
        return learning_rate((iterations_done + 1) * config.batch_size, config)

    return optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm),
        optax.adam(schedule, eps=config.adam_eps),
    )


def bootstrap_truncation(
    reward: jax.Array,
    truncated: jax.Array,
    final_value: jax.Array,
    gamma: float,
) -> jax.Array:
    """SB3's truncation bootstrap: ``r + gamma V(final_obs)`` where truncated."""
    return reward + gamma * final_value * truncated


def compute_gae(
    reward: jax.Array,
    value: jax.Array,
    done: jax.Array,
    last_value: jax.Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation (SB3 ``compute_returns_and_advantage``).

    ``delta_t = r_t + gamma V_{t+1} (1 - done_t) - V_t``,
    ``A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}``, returns ``A + V``.

    Args:
      reward: [T, B] rewards (truncation bootstrap already added).
      value: [T, B] V(obs_t).
      done: [T, B] 1.0 where step t ended its episode.
      last_value: [B] V of the observation after the last step.
      gamma: discount. gae_lambda: GAE lambda.

    Returns:
      (advantage, returns): [T, B] each.
    """
    next_value = jnp.concatenate([value[1:], last_value[None]], axis=0)
    not_done = 1.0 - done
    delta = reward + gamma * next_value * not_done - value

    def body(adv_next, x):
        delta_t, not_done_t = x
        adv = delta_t + gamma * gae_lambda * not_done_t * adv_next
        return adv, adv

    _, advantage = jax.lax.scan(
        body, jnp.zeros_like(last_value), (delta, not_done), reverse=True
    )
    return advantage, advantage + value


def policy_loss(ratio: jax.Array, advantage: jax.Array, clip_eps: float) -> jax.Array:
    """Clipped surrogate: ``-mean(min(ratio A, clip(ratio, 1 -+ eps) A))``."""
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    return -jnp.mean(jnp.minimum(ratio * advantage, clipped * advantage))


def value_loss(
    value: jax.Array, old_value: jax.Array, returns: jax.Array, clip_value
) -> jax.Array:
    """SB3's value loss: ``MSE(returns, V)`` with V clipped around the old value.

    Args:
      value: [N] new predictions. old_value: [N] rollout predictions.
      returns: [N] GAE returns. clip_value: float or None (no clipping).
    """
    if clip_value is not None:
        value = old_value + jnp.clip(value - old_value, -clip_value, clip_value)
    return jnp.mean((returns - value) ** 2)


def normalize(advantage: jax.Array) -> jax.Array:
    """Per-minibatch normalisation, SB3: ``(A - mean) / (std + 1e-8)``.

    ``std`` is the sample standard deviation (ddof 1), as torch's ``Tensor.std``.
    """
    return (advantage - advantage.mean()) / (advantage.std(ddof=1) + 1e-8)


def loss_fn(params, apply_fn, batch: Batch, config, key) -> tuple[jax.Array, dict]:
    """Total PPO loss of a minibatch and its terms.

    ``loss = policy + vf_coef * value - ent_coef * entropy`` (SB3). ``key`` draws the
    sample of the tanh-squashed entropy estimate (unused by the other kinds).
    """
    head, value = apply_fn(params, batch.obs)
    log_prob = dist.log_prob(config.policy_dist, head, batch.action)
    ratio = jnp.exp(log_prob - batch.log_prob)
    advantage = batch.advantage
    if config.normalize_advantage:
        advantage = normalize(advantage)
    pg = policy_loss(ratio, advantage, config.clip_eps)
    vf = value_loss(value, batch.value, batch.returns, config.clip_value)
    entropy = jnp.mean(dist.entropy(config.policy_dist, head, key))
    loss = pg + config.vf_coef * vf - config.ent_coef * entropy
    metrics = {
        "loss": loss,
        "policy_loss": pg,
        "value_loss": vf,
        "entropy": entropy,
        "approx_kl": jnp.mean((ratio - 1.0) - jnp.log(ratio)),
        "clip_fraction": jnp.mean(jnp.abs(ratio - 1.0) > config.clip_eps),
    }
    return loss, metrics


def minibatch_step(params, opt_state, batch: Batch, apply_fn, optimizer, config, key):
    """One gradient step on a minibatch. Returns (params, opt_state, metrics).

    ``key`` draws the tanh-squashed entropy estimate's sample (see :func:`loss_fn`).
    """
    grads, metrics = jax.grad(loss_fn, has_aux=True)(
        params, apply_fn, batch, config, key
    )
    metrics["grad_norm"] = optax.tree.norm(grads)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, metrics


# The metrics `update` returns, each a float32 mean (:func:`loss_fn`'s terms and the
# gradient's norm): what an iteration without learning reports as zeros (the
# iteration's `lax.cond` refuses a branch whose metrics differ from these).
UPDATE_METRICS = (
    "loss",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "grad_norm",
)


def epoch(
    params, opt_state, data: Batch, key, apply_fn, optimizer, config, shard=_identity
):
    """One pass over the data in shuffled minibatches (``lax.scan``).

    Args:
      data: [N, ...] flattened samples, N = batch_size.
      key: shuffling key.
      shard: applied to each minibatch (a sharding constraint on multi-device runs).

    Returns:
      (params, opt_state, metrics averaged over the minibatches).
    """
    n_mb, mb = config.num_minibatches, config.minibatch_size
    k_perm, k_ent = jax.random.split(key)
    perm = jax.random.permutation(k_perm, config.batch_size)[: n_mb * mb]
    minibatches = jax.tree_util.tree_map(
        lambda x: x[perm].reshape((n_mb, mb) + x.shape[1:]), data
    )

    def body(carry, xs):
        p, o = carry
        batch, k = xs
        p, o, m = minibatch_step(p, o, shard(batch), apply_fn, optimizer, config, k)
        return (p, o), m

    xs = (minibatches, jax.random.split(k_ent, n_mb))
    (params, opt_state), metrics = jax.lax.scan(body, (params, opt_state), xs)
    return params, opt_state, jax.tree_util.tree_map(jnp.mean, metrics)


def update(
    params, opt_state, data: Batch, key, apply_fn, optimizer, config, shard=_identity
):
    """``num_epochs`` epochs over the rollout. Returns (params, opt_state, metrics)."""

    def body(carry, k):
        p, o = carry
        p, o, m = epoch(p, o, data, k, apply_fn, optimizer, config, shard)
        return (p, o), m

    keys = jax.random.split(key, config.num_epochs)
    (params, opt_state), metrics = jax.lax.scan(body, (params, opt_state), keys)
    return params, opt_state, jax.tree_util.tree_map(jnp.mean, metrics)


@pytree_dataclass
class TrainState:
    """Everything a resumed run needs: learner, envs, RNG and counters."""

    params: Any
    opt_state: Any
    env_state: Any  # the batched, auto-resetting env's State
    obs_stats: obs_norm.RunningStats  # observation statistics (normalize_obs)
    key: jax.Array
    env_steps: jax.Array  # int, env steps done
    iteration: jax.Array  # int, iterations done


def _episode_stats(state, done) -> dict:
    """Sums over the envs that finished an episode this step."""
    lap = state.info["telemetry"]["lap_time"]
    ep = state.info.get("episode_metrics", {})
    ret = ep.get("return", jnp.zeros_like(done))
    finished = done * jnp.isfinite(lap)
    return {
        "episodes": jnp.sum(done),
        "episode_return": jnp.sum(done * ret),
        "laps": jnp.sum(finished),
        "lap_time_sum": jnp.sum(jnp.where(finished > 0, lap, 0.0)),
        "lap_time_min": jnp.min(jnp.where(finished > 0, lap, jnp.inf)),
    }


def observe(stats: obs_norm.RunningStats, obs: jax.Array, config) -> jax.Array:
    """The policy's input: ``obs`` normalised with ``stats`` if ``normalize_obs``."""
    return obs_norm.normalize(stats, obs) if config.normalize_obs else obs


def act(apply_fn, params, obs: jax.Array, key, config, sde_matrices=None):
    """Sample the policy on (already normalised) ``obs``.

    With ``use_sde`` the sample is ``mean + z @ E`` (:func:`a4wd_jax.networks.
    sde_noise`) with the env's exploration matrix ``sde_matrices [B, L, A]`` (``key``
    unused), else a draw of the distribution.

    Returns:
      (stored sample [B, A], env action [B, A], log pi [B], value [B], head).
    """
    if config.use_sde:
        head, value, latent = apply_fn(params, obs, with_latent=True)
        mean, _ = dist.split_head(head)
        x = mean + networks.sde_noise(latent, sde_matrices)
    else:
        head, value = apply_fn(params, obs)
        x = dist.sample(config.policy_dist, head, key)
    return (
        x,
        dist.to_action(config.policy_dist, x),
        dist.log_prob(config.policy_dist, head, x),
        value,
        head,
    )


class SdeNoise:
    """The gSDE exploration matrices of a batch of envs: drawn by :meth:`start`,
    redrawn every ``sde_sample_freq`` agent steps by :meth:`at` (SB3
    ``reset_noise``: at the start of each rollout and every ``sde_sample_freq``
    steps within it). ``None`` stands for them without ``use_sde``."""

    def __init__(self, params, action_size: int, n: int, config):
        self.params, self.action_size, self.n = params, action_size, n
        self.freq = config.sde_sample_freq
        self.enabled = config.use_sde

    def start(self, key):
        if not self.enabled:
            return None
        return networks.sde_matrices(self.params, self.action_size, key, self.n)

    def at(self, matrices, t, key):
        """The matrices for step ``t`` of a rollout (redrawn where ``t`` is a
        positive multiple of ``sde_sample_freq``)."""
        if not self.enabled or self.freq <= 0:
            return matrices
        return jax.lax.cond(
            (t > 0) & (t % self.freq == 0),
            lambda: self.start(key),
            lambda: matrices,
        )


def action_stats(head: jax.Array, action: jax.Array, config) -> dict:
    """Per action component ``[A]``: the policy's spread and the saturated share."""
    std = dist.action_std(config.policy_dist, head)
    return {
        "policy_std": jnp.mean(std.reshape(-1, std.shape[-1]), axis=0),
        "saturated": jnp.mean(
            (jnp.abs(action) > dist.SATURATED).reshape(-1, action.shape[-1]), axis=0
        ),
    }


def rollout(
    env,
    apply_fn,
    params,
    env_state,
    obs_stats,
    key,
    config,
    shard=_identity,
    warmup: Warmup | None = None,
):
    """``rollout_steps`` steps of every env with sampled actions (``lax.scan``).

    With ``normalize_obs`` each step first merges the observations it acts on into
    ``obs_stats`` and then normalises them (SB3 ``VecNormalize``). With a
    :class:`Warmup`, env i stays as it is (its step's result discarded) while its
    ``hold`` count is positive, the count falling by one each step, and the
    statistics stay frozen where ``learn`` is False (the stagger).

    Returns:
      (env_state, obs_stats, transitions [T, B], last_value [B], statistics: episode
      sums over the rollout and the action statistics of :func:`action_stats`,
      and the warm-up's remaining hold counts where one was given).
    """
    if warmup is None:
        out = _rollout(
            env, apply_fn, params, env_state, obs_stats, key, config, shard, None
        )
        return out[:5]
    return _rollout(
        env, apply_fn, params, env_state, obs_stats, key, config, shard, warmup
    )


def _hold(state, nxt, hold):
    """``nxt`` where an env's ``hold`` count is 0, ``state`` where it is positive."""
    n = hold.shape[0]
    move = hold <= 0

    def pick(a, b):
        if not hasattr(a, "shape") or a.ndim == 0 or a.shape[0] != n:
            return a
        return jnp.where(move.reshape((n,) + (1,) * (a.ndim - 1)), a, b)

    return jax.tree_util.tree_map(pick, nxt, state)


def _rollout(env, apply_fn, params, env_state, obs_stats, key, config, shard, warmup):

    noise = SdeNoise(params, env.action_size, env_state.obs.shape[0], config)
    k_noise = None
    if config.use_sde:  # (the key stream without gSDE is as it always was)
        k_noise, key = jax.random.split(key)

    def body(carry, xs):
        state, stats, matrices, hold = carry
        t, k = xs
        k_act, k_sde = jax.random.split(k) if config.use_sde else (k, None)
        matrices = noise.at(matrices, t, k_sde)
        if config.normalize_obs:
            merged = obs_norm.update(stats, state.obs)
            if warmup is not None:  # frozen in the stagger
                merged = jax.tree_util.tree_map(
                    lambda a, b: jnp.where(warmup.learn, a, b), merged, stats
                )
            stats = merged
        obs = observe(stats, state.obs, config)
        sample, action, log_prob, value, head = act(
            apply_fn, params, obs, k_act, config, matrices
        )
        nxt = shard(env.step(state, action))
        if warmup is not None:
            nxt = _hold(state, nxt, hold)
            hold = jnp.maximum(hold - 1, 0)
        truncated = nxt.info["truncation"] * nxt.done
        # V(final_obs) only matters on truncated steps: skip the forward pass otherwise.
        final_value = jax.lax.cond(
            jnp.any(truncated > 0),
            lambda: apply_fn(params, observe(stats, nxt.info["final_obs"], config))[1],
            lambda: jnp.zeros_like(value),
        )
        reward = config.reward_scale * nxt.reward
        reward = bootstrap_truncation(reward, truncated, final_value, config.gamma)
        tr = Transition(obs, sample, log_prob, value, reward, nxt.done, nxt.reward)
        stats_t = _episode_stats(nxt, nxt.done) | action_stats(head, action, config)
        return (nxt, stats, matrices, hold), (tr, stats_t)

    keys = jax.random.split(key, config.rollout_steps)
    xs = (jnp.arange(config.rollout_steps), keys)
    hold = None if warmup is None else warmup.hold
    carry = (env_state, obs_stats, noise.start(k_noise), hold)
    (env_state, obs_stats, _, hold), (transitions, stats) = jax.lax.scan(
        body, carry, xs
    )
    last_value = apply_fn(params, observe(obs_stats, env_state.obs, config))[1]
    reduce = {"policy_std": jnp.mean, "saturated": jnp.mean}
    stats = {
        k: reduce.get(k, jnp.min if k.endswith("_min") else jnp.sum)(v, axis=0)
        for k, v in stats.items()
    }
    return env_state, obs_stats, transitions, last_value, stats, hold


@pytree_dataclass
class Warmup:
    """What an iteration is asked to do besides training: ``hold`` [B] int32, the
    agent steps each env still stays put, and ``learn`` (bool), False for an
    iteration that only steps the envs (no update, no statistics, no step count).
    Training passes :func:`training` (nothing held, learning); the stagger passes
    :func:`stagger_start`'s offsets with ``learn`` False through the same program.
    """

    hold: jax.Array
    learn: jax.Array


def training(num_envs: int) -> Warmup:
    """The warm-up of a training iteration: no env held, learning on."""
    return Warmup(hold=jnp.zeros((num_envs,), jnp.int32), learn=jnp.asarray(True))


def stagger_start(key, num_envs: int, config) -> Warmup:
    """The stagger's start (SPEC §5): env i held for ``o_i ~ U{0, ..., steps - 1}``
    agent steps (``steps = config.stagger_steps``), learning off."""
    steps = max(config.stagger_steps, 1)
    offset = jax.random.randint(key, (num_envs,), 0, steps).astype(jnp.int32)
    return Warmup(hold=offset, learn=jnp.asarray(False))


def stagger_calls(config) -> int:
    """Calls of the training program that make up the stagger: enough iterations
    (``iterations_per_call`` of ``rollout_steps`` steps each) to cover
    ``stagger_steps`` agent steps, rounded up to whole calls."""
    per_call = config.rollout_steps * config.iterations_per_call
    return -(-config.stagger_steps // per_call)


def make_iteration(env, apply_fn, optimizer, config, shard=_identity):
    """One PPO iteration as a pure function
    ``(TrainState, Warmup) -> (TrainState, Warmup, metrics)``.

    With ``warmup.learn`` False it only runs the rollout (the envs held by
    ``warmup.hold`` stay put): parameters, optimiser, observation statistics and
    the step counters are returned unchanged, the key advanced."""

    def iteration(ts: TrainState, warmup: Warmup):
        key, k_roll, k_upd = jax.random.split(ts.key, 3)
        cap = std_cap(ts.env_steps, config)
        apply = with_std_cap(apply_fn, cap, config)
        env_state, obs_stats, tr, last_value, stats, hold = rollout(
            env,
            apply,
            ts.params,
            ts.env_state,
            ts.obs_stats,
            k_roll,
            config,
            shard,
            warmup,
        )
        advantage, returns = compute_gae(
            tr.reward, tr.value, tr.done, last_value, config.gamma, config.gae_lambda
        )
        data = Batch(
            obs=tr.obs,
            action=tr.action,
            log_prob=tr.log_prob,
            value=tr.value,
            advantage=advantage,
            returns=returns,
        )
        data = jax.tree_util.tree_map(
            lambda x: x.reshape((config.batch_size,) + x.shape[2:]), data
        )

        def learn():
            return update(
                ts.params, ts.opt_state, data, k_upd, apply, optimizer, config, shard
            )

        def skip():  # (no second trace of the update for its metrics' shapes)
            zeros = {k: jnp.zeros((), jnp.float32) for k in UPDATE_METRICS}
            return ts.params, ts.opt_state, zeros

        params, opt_state, metrics = jax.lax.cond(warmup.learn, learn, skip)
        steps = jnp.where(warmup.learn, config.batch_size, 0)
        metrics = {
            **metrics,
            **stats,
            **({"std_cap": cap} if config.std_cap_start else {}),
            "learning_rate": learning_rate(ts.env_steps + config.batch_size, config),
            "reward_mean": jnp.mean(tr.env_reward),
            "value_mean": jnp.mean(tr.value) / config.reward_scale,
        }
        new = TrainState(
            params=params,
            opt_state=opt_state,
            env_state=env_state,
            obs_stats=obs_stats,
            key=key,
            env_steps=ts.env_steps + steps,
            iteration=ts.iteration + jnp.where(warmup.learn, 1, 0),
        )
        return new, Warmup(hold=hold, learn=warmup.learn), metrics

    return iteration
