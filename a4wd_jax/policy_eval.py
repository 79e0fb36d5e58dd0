"""A policy's evaluation programs: the laps that training and the evaluate CLI drive.

`PolicyEvaluator` holds one configuration's single env and network and compiles

* `evaluate_policy`: the study's evaluation, ``eval_laps`` deterministic laps from
  lateral start offsets (`eval_offsets`) and ``eval_sampled_laps`` sampled ones in one
  vmapped scan, summarised by `a4wd_jax.lap_results`;
* `evaluate`: one deterministic episode.

The trainer (`a4wd_jax.train.Trainer`) is a `PolicyEvaluator` and evaluates with
these programs during training; `python -m a4wd_jax.evaluate` builds one for a saved
policy, so a re-driven policy reads what training read, without the trainer.
`build_env` and `build_model` turn a `TrainConfig` into the env and the network.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax import distributions as dist
from a4wd_jax import env as env_mod
from a4wd_jax import lap_results, ppo, wrappers
from a4wd_jax import normalization as obs_norm
from a4wd_jax.config import TrainConfig
from a4wd_jax.networks import ActorCritic


def build_env(config: TrainConfig):
    """The single env (for evaluation) and the batched auto-resetting one."""
    env = env_mod.make_env(**config.env_options)
    return env, wrappers.wrap(env, config.num_envs)


def build_model(config: TrainConfig, action_size: int) -> ActorCritic:
    return ActorCritic(
        action_size=action_size,
        trunk=tuple(config.trunk),
        value_layers=tuple(config.value_layers),
        log_std_init=config.log_std_init,
        policy_dist=config.policy_dist,
        std_head=config.std_head,
        use_sde=config.use_sde,
        full_std=config.full_std,
        learn_features=config.learn_features,
    )


class PolicyEvaluator:
    """The compiled evaluation programs of one configuration's env and network."""

    def __init__(self, config: TrainConfig, env, model: ActorCritic):
        self.config, self.env, self.model = config, env, model
        self._eval = jax.jit(self._eval_lap)
        self._eval_policy = jax.jit(self._policy_laps)

    @classmethod
    def for_config(cls, config: TrainConfig) -> PolicyEvaluator:
        """The evaluator of ``config`` (its env and network, no batched env)."""
        config = config.validate(1)
        env = env_mod.make_env(**config.env_options)
        return cls(config, env, build_model(config, env.action_size))

    def templates(self):
        """Shapes of the network's parameters and of the observation statistics."""
        obs = jax.ShapeDtypeStruct((1, self.env.observation_size), np.float32)
        params = jax.eval_shape(self.model.init, jax.random.PRNGKey(0), obs)
        return params, obs_norm.init(self.env.observation_size)

    def _eval_lap(self, params, obs_stats, key):
        """A deterministic episode (the policy's deterministic action) of one env."""
        kind = self.config.policy_dist

        def act(state):
            obs = ppo.observe(obs_stats, state.obs, self.config)
            return dist.mode_action(kind, self.model.apply(params, obs)[0])

        return wrappers.run_episode(self.env, act, key)

    def eval_offsets(self) -> np.ndarray:
        """[m] the lateral start offsets of an evaluation's deterministic laps: 0
        first (the unperturbed lap), then ``n = eval_laps - 1`` offsets evenly
        spread over ``+-eval_offset`` (for an odd ``n`` the first ``n`` points of
        the ``n + 1``-point grid, so that no offset repeats the unperturbed lap)."""
        n, delta = self.config.eval_laps - 1, self.config.eval_offset
        rest = np.linspace(-delta, delta, n + n % 2)[:n] if n else []
        return np.asarray([0.0, *rest], np.float32)

    def _policy_laps(self, params, obs_stats, cap, key):
        """The laps of :meth:`evaluate_policy` in one vmapped scan.

        Lap ``i < eval_laps`` drives the deterministic action from a standing start
        offset laterally by ``eval_offsets()[i]``; the ``eval_sampled_laps`` after
        them drive the policy's samples (the training distribution: the std ceiling
        ``cap`` of the current step, gSDE matrices redrawn every
        ``sde_sample_freq`` steps or, with -1, every ``rollout_steps``) from the
        unperturbed start. Every lap starts standing on the start line, the
        study's evaluation, also for a run trained on random starts. ``key`` draws
        the sampled laps' noise (:meth:`evaluate_policy` passes the same key at
        every evaluation: common random numbers, so two evaluations differ by the
        policy only).

        Returns:
          (telemetry, metrics, alive, std, saturated), each ``[laps, T, ...]``.
        """
        config, env = self.config, self.env
        apply = ppo.with_std_cap(self.model.apply, cap, config)
        offsets = jnp.asarray(self.eval_offsets())
        n_det, n_sampled = config.eval_laps, config.eval_sampled_laps
        d0 = jnp.concatenate([offsets, jnp.zeros(n_sampled, jnp.float32)])
        sampled = jnp.arange(n_det + n_sampled) >= n_det
        keys = jax.random.split(key, n_det + n_sampled)
        every = config.sde_sample_freq if config.sde_sample_freq > 0 else None
        every = every or config.rollout_steps

        def lap(d, is_sampled, k):
            zero = jnp.float32(0.0)
            start = env_mod.start_state(
                env.params, env.track, env.config, zero, d, zero, zero
            )
            noise = ppo.SdeNoise(params, env.action_size, 1, config)
            k_noise, k_steps = jax.random.split(k)

            def body(carry, xs):
                state, finished, matrices = carry
                t, kt = xs
                k_act, k_sde = jax.random.split(kt)
                if config.use_sde:
                    matrices = jax.lax.cond(
                        (t > 0) & (t % every == 0),
                        lambda: noise.start(k_sde),
                        lambda: matrices,
                    )
                obs = ppo.observe(obs_stats, state.obs, config)[None]
                x, action, _, _, head = ppo.act(
                    apply, params, obs, k_act, config, matrices
                )
                mode = dist.mode_action(config.policy_dist, head)
                action = jnp.where(is_sampled, action, mode)[0]
                nxt = env.step(state, action)
                nxt = jax.tree_util.tree_map(
                    lambda a, b: jnp.where(finished, b, a), nxt, state
                )
                alive = ~finished
                record = (
                    nxt.info["telemetry"],
                    nxt.metrics,
                    alive,
                    dist.action_std(config.policy_dist, head)[0],
                    jnp.abs(action) > dist.SATURATED,
                )
                return (nxt, finished | (nxt.done > 0), matrices), record

            steps = env.episode_length
            xs = (jnp.arange(steps), jax.random.split(k_steps, steps))
            carry = (start, jnp.asarray(False), noise.start(k_noise))
            return jax.lax.scan(body, carry, xs)[1]

        return jax.vmap(lap)(d0, sampled, keys)

    def evaluate_policy(self, params, obs_stats, env_steps: int = 0, seed: int = 0):
        """An evaluation during training (the laps of :meth:`_policy_laps`).

        Returns:
          {"telemetry": the unperturbed deterministic lap's (numpy), "summary": that
          lap's :func:`a4wd_jax.lap_results.episode_result` summary plus the robust
          figures of :func:`a4wd_jax.lap_results.evaluation_summary`}.
        """
        cap = ppo.std_cap(jnp.asarray(env_steps, jnp.float32), self.config)
        out = self._eval_policy(params, obs_stats, cap, jax.random.PRNGKey(seed))
        telemetry, metrics, alive, std, saturated = jax.device_get(out)
        driven = [
            lap_results.episode_result(
                self.env,
                {k: v[i] for k, v in telemetry.items()},
                {k: v[i] for k, v in metrics.items()},
                alive[i],
                usage=i == 0,
            )
            for i in range(alive.shape[0])
        ]
        summary = lap_results.evaluation_summary(
            [lap["summary"] for lap in driven],
            self.config.eval_laps,
            self.eval_offsets(),
            std[0][alive[0]],
            saturated[self.config.eval_laps :][alive[self.config.eval_laps :]],
            self.env.action_names,
        )
        return {"telemetry": driven[0]["telemetry"], "summary": summary}

    def turns(self):
        """The track's turns for lap analysis (brondehach's table, else detected)."""
        return lap_results.track_turns(self.env.track)

    def evaluate(self, params, obs_stats, seed: int = 0) -> dict:
        """Drive one deterministic lap; returns the telemetry and a summary.

        The summary has the lap (finished, lap time, distance, steps, reason) and the
        wheel-usage figures of :func:`a4wd_jax.analysis.wheel_usage_row`.
        """
        episode = jax.device_get(
            self._eval(params, obs_stats, jax.random.PRNGKey(seed))
        )
        return lap_results.episode_result(self.env, *episode)
