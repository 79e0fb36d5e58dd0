"""Our wrappers: vmap, per-episode sums, fresh auto-reset keeping final_obs."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import env as E  # noqa: N812
from a4wd_jax import wrappers as W  # noqa: N812

N = 4
DRIVE = jnp.tile(jnp.array([0.0, 0.5, 0.5, 0.5, 0.5]), (N, 1))


@pytest.fixture(scope="module")
def batched():
    # Random starts, time limit 0.25 s = 5 agent steps.
    env = W.wrap(E.make_env(start="random", time_limit=0.25), N)
    return env, jax.jit(env.reset), jax.jit(env.step)


def test_vmap_reset_shapes(batched):
    env, reset, _ = batched
    st = reset(jax.random.PRNGKey(0))
    assert st.obs.shape == (N, 28)
    assert st.reward.shape == (N,)
    assert st.info["rng"].shape == (N, 2)
    assert st.info["final_obs"].shape == (N, 28)
    # Each env got its own key: different random starts.
    assert len(set(np.asarray(st.pipeline_state.s).tolist())) == N


def test_auto_reset_fresh_with_final_obs(batched):
    _, reset, step = batched
    st = reset(jax.random.PRNGKey(0))
    s_first = np.asarray(st.pipeline_state.s)
    rewards = []
    for _ in range(4):
        st = step(st, DRIVE)
        rewards.append(np.asarray(st.reward))
        assert not np.any(np.asarray(st.done))
    pre_obs = np.asarray(st.obs)
    st = step(st, DRIVE)
    rewards.append(np.asarray(st.reward))
    np.testing.assert_array_equal(np.asarray(st.done), np.ones(N))
    np.testing.assert_array_equal(np.asarray(st.info["truncation"]), np.ones(N))
    ps = st.pipeline_state
    # A new episode: counters back to 0, new random starts (not the cached first).
    np.testing.assert_array_equal(np.asarray(ps.steps), np.zeros(N))
    np.testing.assert_array_equal(np.asarray(ps.distance), np.zeros(N))
    assert not np.allclose(np.asarray(ps.s), s_first)
    # final_obs is the finished episode's last observation, obs the new first one.
    final = np.asarray(st.info["final_obs"])
    assert not np.allclose(final, np.asarray(st.obs))
    assert np.all(np.abs(final - pre_obs)[:, 23] < 0.01)  # vx moves < 3 m/s in 0.05 s
    # Episode sums at the done step: 5 steps and the sum of the 5 rewards.
    em = st.info["episode_metrics"]
    np.testing.assert_array_equal(np.asarray(em["length"]), np.full(N, 5.0))
    np.testing.assert_allclose(
        np.asarray(em["return"]), np.sum(rewards, axis=0), rtol=1e-5
    )
    # ... and they restart on the next step.
    st = step(st, DRIVE)
    np.testing.assert_array_equal(
        np.asarray(st.info["episode_metrics"]["length"]), np.ones(N)
    )
    np.testing.assert_array_equal(np.asarray(st.pipeline_state.steps), np.ones(N))


def test_only_finished_envs_reset(batched):
    _, reset, step = batched
    st = reset(jax.random.PRNGKey(1))
    # Turn env 0 around (cos(angle) < 0): it terminates on the first step.
    ps = st.pipeline_state
    car = ps.car.replace(yaw=ps.car.yaw.at[0].add(math.pi))
    st = st.replace(
        pipeline_state=ps.replace(car=car, angle=ps.angle.at[0].add(math.pi))
    )
    nxt = step(st, DRIVE)
    np.testing.assert_array_equal(np.asarray(nxt.done), [1.0, 0.0, 0.0, 0.0])
    assert float(nxt.metrics["term_turned_back"][0]) == 1.0
    np.testing.assert_array_equal(np.asarray(nxt.pipeline_state.steps), [0, 1, 1, 1])
    obs, final = np.asarray(nxt.obs), np.asarray(nxt.info["final_obs"])
    np.testing.assert_array_equal(final[1:], obs[1:])
    assert not np.allclose(final[0], obs[0])


def test_reset_is_deterministic(batched):
    _, reset, step = batched
    a = step(reset(jax.random.PRNGKey(5)), DRIVE)
    b = step(reset(jax.random.PRNGKey(5)), DRIVE)
    np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))


def test_standing_start_reset_equals_a_fresh_reset():
    # A standing start ignores the key, so the wrapper reuses its one reset state;
    # it must equal what a fresh reset of the env gives, field by field.
    single = E.make_env(time_limit=0.1)  # truncates every 2 agent steps
    assert single.reset_is_deterministic
    env = W.wrap(single, N)
    st = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for _ in range(2):
        st = step(st, DRIVE)
    assert np.all(np.asarray(st.done) == 1.0)
    # A fresh batched reset with other keys, as the wrapper would otherwise compute.
    keys = jax.random.split(jax.random.PRNGKey(123), N)
    fresh = jax.jit(jax.vmap(single.reset))(keys)
    for a, b in zip(
        jax.tree_util.tree_leaves((st.pipeline_state, st.obs)),
        jax.tree_util.tree_leaves((fresh.pipeline_state, fresh.obs)),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The finished episode's last observation is kept apart.
    assert not np.allclose(np.asarray(st.info["final_obs"]), np.asarray(st.obs))


def test_reset_where_done_equals_a_whole_batch_reset():
    """Only the finished envs are reset, each from its own key: the same states as
    resetting all N and selecting with done, for 0, 1, K, K + 1 and N finished."""
    n, k = 8, 3
    env = W.VmapWrapper(E.make_env(start="random"))

    def reset(keys):
        st = env.reset(keys)
        return st.pipeline_state, st.obs

    keys = jax.random.split(jax.random.PRNGKey(1), n)
    jreset = jax.jit(reset)  # one program for both (eagerly, one per operation)
    current = jreset(jax.random.split(jax.random.PRNGKey(2), n))
    fn = jax.jit(lambda done: W.reset_where_done(reset, done, keys, current, k))
    whole = jreset(keys)
    rng = np.random.default_rng(0)
    for count in (0, 1, k, k + 1, n):
        done = np.zeros(n, bool)
        done[rng.choice(n, count, replace=False)] = True
        got = fn(jnp.asarray(done))
        for g, new, old in zip(
            jax.tree_util.tree_leaves(got),
            jax.tree_util.tree_leaves(whole),
            jax.tree_util.tree_leaves(current),
            strict=True,
        ):
            g, new, old = np.asarray(g), np.asarray(new), np.asarray(old)
            # The others are untouched, bit for bit. A reset of K envs is the same
            # computation as one of N, but XLA vectorises a batch of K differently:
            # float results may differ in the last bits (seen: up to 4 ulp in a lidar
            # ray, 0.06 mm of 149 m).
            np.testing.assert_array_equal(g[~done], old[~done], err_msg=str(count))
            if np.issubdtype(g.dtype, np.floating):
                np.testing.assert_allclose(
                    g[done], new[done], rtol=1e-6, atol=1e-30, err_msg=str(count)
                )
            else:
                np.testing.assert_array_equal(g[done], new[done], err_msg=str(count))


def test_auto_reset_capacity_does_not_change_the_states():
    """Random starts, short episodes: capacity 1 (partial resets and, when two envs
    finish together, the whole-batch fallback) gives the states of capacity N (to
    float32 rounding: see the test above)."""
    runs = []
    for capacity in (1, N):
        base = W.EpisodeWrapper(
            W.VmapWrapper(E.make_env(start="random", time_limit=0.25), N)
        )
        env = W.AutoResetWrapper(base, reset_capacity=capacity)
        step = jax.jit(env.step)
        st = env.reset(jax.random.PRNGKey(3))
        for _ in range(12):
            st = step(st, DRIVE)
        runs.append(jax.tree_util.tree_leaves((st.pipeline_state, st.obs, st.info)))
    for a, b in zip(*runs, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
        else:
            np.testing.assert_array_equal(a, b)


def test_scan_episode_hands_each_step_its_key_and_holds_after_the_end():
    """A 5-step time limit in an 8-step scan: the steps after the end hold the last
    state and are not alive; step i acts on the i-th of ``split(act_key, 8)``
    (checked against stepping by hand); ``record`` sees the state the action was
    taken in."""
    env = E.make_env(start="standing", time_limit=0.25)
    act_key = jax.random.PRNGKey(7)

    def act(state, key):
        return jax.random.uniform(key, (5,), minval=-1.0)

    (obs, s), alive = jax.jit(
        lambda k: W.scan_episode(
            env, act, k, 8, lambda st, nxt: (st.obs, nxt.pipeline_state.s), act_key
        )
    )(jax.random.PRNGKey(0))
    assert np.asarray(alive).tolist() == [True] * 5 + [False] * 3
    s = np.asarray(s)
    assert np.all(s[5:] == s[4])
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for i, key in enumerate(jax.random.split(act_key, 8)[:5]):
        # (jitted in the scan, by hand apart: equal to float32 rounding)
        np.testing.assert_allclose(obs[i], state.obs, rtol=1e-5, atol=1e-9)
        state = step(state, act(state, key))
        np.testing.assert_allclose(s[i], float(state.pipeline_state.s), rtol=1e-6)


def test_a_random_start_step_holds_one_reset_program(monkeypatch):
    """The auto-reset step of random starts holds the env's step and one reset of K
    envs: two lidar scans in its program (the whole-batch case runs the same reset
    in more rounds), where a standing start (its first state reused) holds one."""
    from a4wd_jax import lidar

    traced = []
    original = lidar._scan_op

    def counting(*static):  # every scan of a program calls the op once as it is traced
        op = original(*static)

        def call(*args):
            traced.append(1)
            return op(*args)

        return call

    monkeypatch.setattr(lidar, "_scan_op", counting)
    counts = {}
    for start in ("standing", "random"):
        env = W.wrap(E.make_env(start=start), 16)
        state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
        traced.clear()
        jax.make_jaxpr(env.step)(state, jnp.zeros((16, env.action_size)))
        counts[start] = len(traced)
    # (Counted at the op, not at `scan_batch`: JAX's trace cache hands a scan of a
    # shape it has traced to later calls without tracing it again.)
    assert counts["standing"] > 0
    assert counts["random"] == 2 * counts["standing"], counts


def test_wrapped_env_is_traced_once_per_shape_into_the_same_program(monkeypatch):
    """`wrap`'s `TracedOnceWrapper`: a second program that steps the same batch gets
    the cached trace (the env's step is not traced again), and the program is the
    one the wrappers give without it, to the text of its StableHLO."""
    env = E.make_env()
    calls = []
    step = env.step

    def counting(state, action):
        calls.append(1)
        return step(state, action)

    monkeypatch.setattr(env, "step", counting)
    plain = W.AutoResetWrapper(W.EpisodeWrapper(W.VmapWrapper(env, 4)))
    once = W.wrap(env, 4)
    state = jax.eval_shape(plain.reset, jax.random.PRNGKey(0))
    action = jnp.zeros((4, env.action_size))
    jax.make_jaxpr(lambda s, a: once.step(s, a).reward.sum())(state, action)
    jax.make_jaxpr(lambda s, a: once.step(s, a).obs)(state, action)
    assert len(calls) == 1  # two programs, one trace of the env's step
    jax.make_jaxpr(once.step)(state, jnp.zeros((4, env.action_size), jnp.bfloat16))
    assert len(calls) == 2  # a new input type is a new trace
    text = [jax.jit(w.step).lower(state, action).as_text() for w in (plain, once)]
    assert text[0] == text[1]
