"""Batching, episode statistics and auto-reset for the racing env (brax `Wrapper`s).

brax's own training wrappers (``brax.envs.wrappers.training``) also work on
:class:`a4wd_jax.env.RacingEnv`; these differ where bootstrapping and fresh starts
need it (SPEC §4.1):

* `AutoResetWrapper` resets each finished env afresh, with a new key per env (so
  random starts differ from episode to episode; brax restores a cached first state),
  and keeps the finished episode's last observation in ``info["final_obs"]`` so that
  a time-limit truncation can be bootstrapped with V(final_obs).
* `EpisodeWrapper` keeps running per-episode sums (return, length, every metric) in
  ``info["episode_metrics"]``; on a ``done`` step they hold the finished episode's
  totals and they restart on the next step. The time limit itself is the env's own
  (``EnvConfig.time_limit``), not the wrapper's.

Order: ``AutoResetWrapper(EpisodeWrapper(VmapWrapper(env, num_envs)))``, as `wrap`
builds it. On a step where an env finishes, ``obs`` and ``pipeline_state`` are the new
episode's first ones, while ``reward``, ``done``, ``metrics``, ``info["telemetry"]``
and ``info["truncation"]`` describe the step that ended the old episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper


def _batch_ndim(keys: jax.Array) -> int:
    """Number of batch axes of a PRNG key array (raw uint32 [..., 2] or typed)."""
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        return keys.ndim
    return keys.ndim - 1


def _split(keys: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Split every key of a batch of keys in two (same shapes as ``keys``)."""
    split = jax.random.split
    for _ in range(_batch_ndim(keys)):
        split = jax.vmap(split)
    both = split(keys)
    axis = _batch_ndim(keys)
    return jnp.take(both, 0, axis=axis), jnp.take(both, 1, axis=axis)


class VmapWrapper(Wrapper):
    """Vectorises an env with ``jax.vmap``.

    Args:
      env: the env for one car.
      batch_size: if given, `reset` also accepts one key and splits it into this many.
    """

    def __init__(self, env: Env, batch_size: int | None = None):
        super().__init__(env)
        self.batch_size = batch_size

    def reset(self, rng: jax.Array) -> State:
        """Args: rng: one key (with ``batch_size``) or [B] keys. Returns: [B] states."""
        if self.batch_size is not None and _batch_ndim(rng) == 0:
            rng = jax.random.split(rng, self.batch_size)
        return jax.vmap(self.env.reset)(rng)

    def step(self, state: State, action: jax.Array) -> State:
        """Args: state: [B] states; action: [B, A]. Returns: [B] states."""
        return jax.vmap(self.env.step)(state, action)


class EpisodeWrapper(Wrapper):
    """Running per-episode sums in ``info["episode_metrics"]``.

    Keys: ``return`` (sum of rewards), ``length`` (agent steps) and every entry of
    ``metrics`` (so ``term_*`` give the episode's end reason, ``nonfinite_actions``
    its count). Works batched or not.
    """

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        zeros = jnp.zeros_like(state.reward)
        sums = {"return": zeros, "length": zeros}
        sums.update({k: jnp.zeros_like(v) for k, v in state.metrics.items()})
        info = dict(state.info)
        info["episode_metrics"] = sums
        info["episode_done"] = jnp.zeros_like(state.done)
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        keep = 1.0 - state.info["episode_done"]
        nstate = self.env.step(state, action)
        old = state.info["episode_metrics"]
        sums = {
            "return": old["return"] * keep + nstate.reward,
            "length": old["length"] * keep + 1.0,
        }
        sums.update({k: old[k] * keep + v for k, v in nstate.metrics.items()})
        info = dict(nstate.info)
        info["episode_metrics"] = sums
        info["episode_done"] = nstate.done
        return nstate.replace(info=info)


def reset_where_done(reset, done, keys, current, capacity: int):
    """Fresh starts for the finished envs only: ``current`` with those rows replaced.

    ``reset(keys [K]) -> (pipeline_state, obs)`` of K envs. The finished envs are
    reset ``capacity`` at a time (in index order), each from its own key, and
    scattered back; a while loop takes another K while any are left, so a step
    where more than K finished (every env, at worst) reuses the same reset of K
    envs. The program holds that one reset (with its lidar scan), not a second one
    of the whole batch. Either way env i's new start is ``reset(keys[i])`` and the
    other envs keep ``current``: the states of resetting the whole batch and
    selecting with ``done``, at K / N of the cost on most steps.

    Args:
      reset: batched reset of ``(pipeline_state, obs)`` from a batch of keys.
      done: [N] bool. keys: [N] keys. current: the batch's (pipeline_state, obs).
      capacity: K, the finished envs reset per round.
    """
    n = done.shape[0]

    def body(carry):
        state, left = carry
        (idx,) = jnp.nonzero(left, size=capacity, fill_value=n)
        fresh = reset(keys[jnp.minimum(idx, n - 1)])
        # Slots past the finished envs hold index n: dropped by the scatter.
        state = jax.tree_util.tree_map(
            lambda old, new: old.at[idx].set(new, mode="drop"), state, fresh
        )
        return state, left.at[idx].set(False, mode="drop")

    return jax.lax.while_loop(lambda c: c[1].any(), body, (current, done))[0]


class AutoResetWrapper(Wrapper):
    """Resets each finished env afresh (new key) and keeps ``info["final_obs"]``.

    Each env's key lives in ``info["rng"]``; it is split on every step, one half for
    a possible reset. Only the finished envs are reset (:func:`reset_where_done`:
    ``reset_capacity`` of them at a time, default N / 16, without touching the
    others; more rounds on the rare steps where more finish), and ``pipeline_state`` and
    ``obs`` are replaced where ``done``. ``info["final_obs"]`` is the observation the
    env reached on this step, before any reset (equal to ``obs`` where not done).

    When the env's reset ignores its key (``reset_is_deterministic``: standing
    starts), a fresh reset is the same state every time; it is computed once, kept in
    ``info["first_state"]``, and reused, which is exactly what resetting afresh would
    give at none of the cost (a reset includes a lidar scan).
    """

    def __init__(self, env: Env, reset_capacity: int | None = None):
        super().__init__(env)
        self.reset_capacity = reset_capacity

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        batch = state.done.shape
        if batch and _batch_ndim(rng) == 0:
            rng = jax.random.split(jax.random.fold_in(rng, 1), batch[0])
        else:
            rng = _split(rng)[1]
        info = dict(state.info)
        info["rng"] = rng
        info["final_obs"] = state.obs
        if self._deterministic():
            info["first_state"] = (state.pipeline_state, state.obs)
        return state.replace(info=info)

    def _deterministic(self) -> bool:
        return bool(getattr(self.env, "reset_is_deterministic", False))

    def _capacity(self, n: int) -> int:
        if self.reset_capacity is not None:
            return max(1, min(self.reset_capacity, n))
        return max(1, n // 16)

    def step(self, state: State, action: jax.Array) -> State:
        nstate = self.env.step(state, action)
        keys, reset_keys = _split(state.info["rng"])
        done = nstate.done > 0.0
        current = (nstate.pipeline_state, nstate.obs)
        if self._deterministic():
            first = state.info["first_state"]

            def where_done(new, old):
                mask = jnp.reshape(done, done.shape + (1,) * (new.ndim - done.ndim))
                return jnp.where(mask, new, old)

            pipeline_state, obs = jax.tree_util.tree_map(where_done, first, current)
        elif done.ndim == 1:

            def reset(k):
                new = self.env.reset(k)
                return new.pipeline_state, new.obs

            pipeline_state, obs = reset_where_done(
                reset, done, reset_keys, current, self._capacity(done.shape[0])
            )
        else:  # a single env (no batch axis)
            new = self.env.reset(reset_keys)
            pipeline_state, obs = jax.tree_util.tree_map(
                lambda a, b: jnp.where(done, a, b),
                (new.pipeline_state, new.obs),
                current,
            )
        info = dict(nstate.info)
        info["rng"] = keys
        info["final_obs"] = nstate.obs
        return nstate.replace(pipeline_state=pipeline_state, obs=obs, info=info)


class TracedOnceWrapper(Wrapper):
    """``step`` and ``reset`` traced once per shape: ``jax.jit(..., inline=True)``
    functions made once per wrapper.

    A program that calls them (the trainer's initial state, whose reset scans
    the batch, and its iteration, whose rollout steps and resets it) gets JAX's
    cached trace of the env at those shapes instead of tracing the whole env
    again; `inline` splices the cached equations into the caller's, so the
    program, and what it computes, is the one a fresh trace gives (a call left
    to XLA to inline is not: it moved the last ulps of the stagger when the
    stagger had a program of its own).
    """

    def __init__(self, env: Env):
        super().__init__(env)
        self._step = jax.jit(env.step, inline=True)
        self._reset = jax.jit(env.reset, inline=True)

    def reset(self, rng: jax.Array) -> State:
        return self._reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        return self._step(state, action)


def wrap(env: Env, num_envs: int) -> Wrapper:
    """``AutoResetWrapper(EpisodeWrapper(VmapWrapper(env, num_envs)))``, traced once
    per shape (`TracedOnceWrapper`).

    ``reset(key)`` then gives ``num_envs`` envs; ``step(state, actions [num_envs, A])``.
    """
    return TracedOnceWrapper(
        AutoResetWrapper(EpisodeWrapper(VmapWrapper(env, num_envs)))
    )


def scan_episode(env: Env, act, key: jax.Array, steps: int, record, act_key=None):
    """One episode of a single (unbatched) env in one ``lax.scan`` of ``steps``.

    After the step that ends the episode the state is held, and ``alive`` marks the
    steps that count.

    Args:
      env: the env of one car (no auto-reset).
      act: ``(state, key) -> action``; ``key`` is one of ``steps`` keys split from
        ``act_key`` (a sampling policy), or None where ``act_key`` is None.
      key: reset key.
      steps: static scan length.
      record: ``(state, next_state) -> pytree`` kept per step (the state the action
        was taken in, and the state after the step).

    Returns:
      (records stacked over the steps ([T, ...]), alive: [T] bool, True up to and
      including the last step).
    """

    def body(carry, k):
        state, finished = carry
        nxt = env.step(state, act(state, k))
        nxt = jax.tree_util.tree_map(lambda a, b: jnp.where(finished, b, a), nxt, state)
        alive = ~finished
        finished = finished | (nxt.done > 0)
        return (nxt, finished), (record(state, nxt), alive)

    keys = None if act_key is None else jax.random.split(act_key, steps)
    carry = (env.reset(key), jnp.asarray(False))
    _, (records, alive) = jax.lax.scan(body, carry, keys, length=steps)
    return records, alive


def run_episode(env: Env, act, key: jax.Array, max_steps: int | None = None):
    """One episode of a single env under a deterministic ``act: state -> action``
    (a policy's mode, a scripted driver): :func:`scan_episode` keeping the
    telemetry and the metrics.

    Args:
      key: reset key. max_steps: static scan length (default
        ``env.episode_length``).

    Returns:
      (telemetry, metrics, alive): ``info["telemetry"]`` and ``metrics`` stacked over
      the steps ([T, ...]) and [T] bool, True up to and including the last step.
    """
    n = env.episode_length if max_steps is None else max_steps
    (telemetry, metrics), alive = scan_episode(
        env,
        lambda state, _: act(state),
        key,
        n,
        lambda _, nxt: (nxt.info["telemetry"], nxt.metrics),
    )
    return telemetry, metrics, alive
