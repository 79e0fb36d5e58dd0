"""The racing env: reward Eq. 1-3, terminations, observation, telemetry, brax.

Scenarios are built by placing the car by hand on brondehach's start straight
(s = 0 ... 300 m is straight, heading ~0, half widths 6.5 m, borders 1 m, barriers
11.5 m left and 22.5 m right at s = 0 ... 20) and taking one agent step.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import a4wd_jax
from a4wd_jax import dynamics, lidar
from a4wd_jax import env as E  # noqa: N812

ZERO5 = jnp.zeros(5)
# Eq. 2 for a zero action: 5 * (0 / 15 - 1.2 + 1)^2 = 5 * 0.04 = 0.2.
ZERO_PENALTY = 0.2


@pytest.fixture(scope="module")
def env():
    return E.make_env()


@pytest.fixture(scope="module")
def jstep():
    # One compile per config; params and track are traced arguments.
    return jax.jit(E.step, static_argnums=2)


@pytest.fixture(scope="module")
def jreset():
    return jax.jit(E.reset, static_argnums=2)


@pytest.fixture(scope="module")
def start(env, jreset):
    return jreset(env.params, env.track, env.config, jax.random.PRNGKey(0))


def place(env, state, s, d=0.0, dyaw=0.0, vx=0.0, vy=0.0, **fields):
    """``state`` with the car at Frenet (s, d), heading error dyaw, speed (vx, vy)."""
    track = env.track
    i = int(s // float(track.spacing))
    ex = float(track.x[i + 1] - track.x[i])
    ey = float(track.y[i + 1] - track.y[i])
    h = math.atan2(ey, ex)
    f = s / float(track.spacing) - i
    x = float(track.x[i]) + f * ex - math.sin(h) * d
    y = float(track.y[i]) + f * ey + math.cos(h) * d
    car = dynamics.init_state(env.params, x, y, E.trk.wrap_angle(h + dyaw), vx)
    car = car.replace(vy=jnp.float32(vy))
    s1, d1, angle = E._frenet(track, car, s)
    ps = state.pipeline_state.replace(car=car, s=s1, d=d1, angle=angle)
    ps = ps.replace(
        **{k: jnp.asarray(v, getattr(ps, k).dtype) for k, v in fields.items()}
    )
    return state.replace(pipeline_state=ps)


def flags(state):
    return {k[5:]: float(v) for k, v in state.metrics.items() if k.startswith("term_")}


def only(state, reason):
    got = flags(state)
    assert got[reason] == 1.0, got
    assert sum(got.values()) == 1.0, got
    assert float(state.done) == 1.0
    assert float(state.info["truncation"]) == 0.0


def test_action_penalty_hand_worked():
    # (|a| / 15 - 0.2)^2 per component:
    #   2   -> (0.13333 - 0.2)^2 = 0.0044444
    #  -3   -> (0.2 - 0.2)^2     = 0
    #   0.5 -> (0.03333 - 0.2)^2 = 0.0277778
    #   0   -> (0 - 0.2)^2       = 0.04
    #   1   -> (0.06667 - 0.2)^2 = 0.0177778     sum = 0.09
    cfg = E.EnvConfig()
    a = jnp.array([2.0, -3.0, 0.5, 0.0, 1.0])
    assert float(E.action_penalty(a, cfg)) == pytest.approx(0.09, abs=1e-6)
    # The cap: |a| = 1e6 is charged as 1e3: (1000/15 - 0.2)^2 = 4417.7778.
    assert float(E.action_penalty(jnp.array([1e6]), cfg)) == pytest.approx(
        (1000 / 15 - 0.2) ** 2, rel=1e-5
    )


def test_action_penalty_minimum_at_three():
    cfg = E.EnvConfig()
    grid = jnp.linspace(-6.0, 6.0, 1201)
    pen = jax.vmap(lambda a: E.action_penalty(a[None], cfg))(grid)
    best = np.abs(np.asarray(grid)[np.argsort(np.asarray(pen))[:2]])
    np.testing.assert_allclose(best, [3.0, 3.0], atol=1e-5)
    assert float(pen.min()) == pytest.approx(0.0, abs=1e-10)
    # 0.04 at 0, 0.017778 at 1: the feasible range is not the cheapest.
    assert float(E.action_penalty(jnp.zeros(1), cfg)) == pytest.approx(0.04)
    assert float(E.action_penalty(jnp.ones(1), cfg)) == pytest.approx(0.0177778, 1e-4)


def test_wrap_progress_across_the_line():
    L = jnp.float32(3919.32)
    # From s = 3918.82 to s = 0.5: 0.5 + 0.5 = 1.0 m forwards, not -3918.3.
    assert float(E.wrap_progress(0.5 - 3918.82, L)) == pytest.approx(1.0, abs=1e-3)
    assert float(E.wrap_progress(3918.82 - 0.5, L)) == pytest.approx(-1.0, abs=1e-3)
    assert float(E.wrap_progress(jnp.float32(2.5), L)) == pytest.approx(2.5)


def test_reward_eq3_on_raw_action(env, jstep, start):
    a = jnp.array([2.0, -3.0, 0.5, 0.0, 1.0])
    st = jstep(env.params, env.track, env.config, start, a)
    m = st.metrics
    assert float(m["reward_action"]) == pytest.approx(0.09, abs=1e-6)
    assert float(m["reward_termination"]) == 0.0
    assert float(st.reward) == pytest.approx(
        float(m["reward_progress"] + m["reward_termination"] - m["reward_action"]),
        abs=1e-6,
    )
    # The car is driven by the clipped action: full left steer, FL full brake.
    tel = st.info["telemetry"]
    assert float(tel["steer"]) > 0.0
    assert float(tel["brake_torque"][0]) == pytest.approx(
        float(env.params.brake_torque[0])
    )
    assert float(st.done) == 0.0


def test_progress_across_start_finish_line(env, jstep, start):
    L = float(env.track.length)
    # 20 m/s from 1 m before the line: about 20 * 0.05 = 1.0 m, the line crossed.
    st = place(env, start, L - 1.0, vx=20.0)
    nxt = jstep(env.params, env.track, env.config, st, ZERO5)
    prog = float(nxt.metrics["reward_progress"])
    assert prog == pytest.approx(1.0, abs=0.02)
    assert float(nxt.pipeline_state.s) < 0.1
    assert float(nxt.pipeline_state.distance) == pytest.approx(prog)
    assert float(nxt.done) == 0.0


def test_nonfinite_actions_count_as_zero(env, jstep, start):
    a = jnp.array([jnp.nan, jnp.inf, -jnp.inf, 0.0, 0.0])
    st = jstep(env.params, env.track, env.config, start, a)
    assert float(st.metrics["nonfinite_actions"]) == 3.0
    assert float(st.metrics["reward_action"]) == pytest.approx(ZERO_PENALTY)
    assert np.all(np.isfinite(np.asarray(st.obs)))
    assert float(st.done) == 0.0


def test_nonfinite_state_terminates_and_is_replaced(env, jstep, start):
    st = place(env, start, 20.0, vx=10.0)
    car = st.pipeline_state.car.replace(vy=jnp.float32(jnp.nan))
    st = st.replace(pipeline_state=st.pipeline_state.replace(car=car))
    nxt = jstep(env.params, env.track, env.config, st, ZERO5)
    only(nxt, "non_finite")
    assert float(nxt.metrics["reward_progress"]) == 0.0
    assert float(nxt.metrics["reward_termination"]) == 0.0
    ps = nxt.pipeline_state.replace(lap_time=jnp.float32(0.0))  # NaN: not finished
    leaves = jax.tree_util.tree_leaves((ps, nxt.obs, nxt.reward))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)


def test_off_track(env, jstep, start):
    # d = 9 m: track_pos = 9 / 6.5 = 1.38 > 1.2; body corners at 9 +- 0.97 m stay
    # inside the 11.5 m barrier. Reward: ~0 progress - 10 - 0.2.
    st = jstep(env.params, env.track, env.config, place(env, start, 10.0, d=9.0), ZERO5)
    only(st, "off_track")
    assert float(st.reward) == pytest.approx(-10.2, abs=1e-3)


def test_turned_back(env, jstep, start):
    # Pointing backwards at rest: cos(angle) = -1 < 0; ds/dt = 0 is not backwards.
    st = place(env, start, 20.0, dyaw=math.pi)
    st = jstep(env.params, env.track, env.config, st, ZERO5)
    only(st, "turned_back")
    assert float(st.reward) == pytest.approx(-10.2, abs=1e-3)


def test_barrier_has_priority_over_off_track(env, jstep, start):
    # d = 11 m: off track (1.69) and the left corners at 11 + 0.97 = 11.97 m lie beyond
    # the 11.5 m barrier: damage is reported and one -10 paid (not -20).
    st = jstep(
        env.params, env.track, env.config, place(env, start, 10.0, d=11.0), ZERO5
    )
    only(st, "damage")
    assert float(st.metrics["reward_termination"]) == -10.0
    assert float(st.reward) == pytest.approx(-10.2, abs=1e-3)


def test_backwards(env, jstep, start):
    # Rolling backwards at 5 m/s: ds/dt ~ -5 < -0.1; progress ~ -0.25 m.
    st = jstep(
        env.params, env.track, env.config, place(env, start, 20.0, vx=-5.0), ZERO5
    )
    only(st, "backwards")
    prog = float(st.metrics["reward_progress"])
    assert prog == pytest.approx(-0.25, abs=0.01)
    assert float(st.reward) == pytest.approx(prog - 10.0 - ZERO_PENALTY, abs=1e-4)


def test_low_progress(env, jstep, start):
    # Step 501 (> 500) with an episode reward of -1: low progress.
    st = place(env, start, 20.0, steps=500, episode_reward=-1.0)
    nxt = jstep(env.params, env.track, env.config, st, ZERO5)
    only(nxt, "low_progress")
    assert float(nxt.reward) == pytest.approx(-10.2, abs=1e-3)
    # Step 500 itself does not count.
    st = place(env, start, 20.0, steps=499, episode_reward=-1.0)
    nxt = jstep(env.params, env.track, env.config, st, ZERO5)
    assert float(nxt.done) == 0.0


def test_finish_with_interpolated_lap_time(env, jstep, start):
    # 0.5 m short of 3900 m at 20 m/s after 100 steps (5.0 s): the finish is crossed
    # 0.5 / 20 = 0.025 s into the step (coasting loses < 0.02 m/s): lap 5.025 s.
    st = place(env, start, 20.0, vx=20.0, steps=100, distance=3899.5)
    nxt = jstep(env.params, env.track, env.config, st, ZERO5)
    only(nxt, "finish")
    assert float(nxt.metrics["reward_termination"]) == 100.0
    prog = float(nxt.metrics["reward_progress"])
    assert prog == pytest.approx(1.0, abs=0.01)
    assert float(nxt.reward) == pytest.approx(prog + 100.0 - ZERO_PENALTY, abs=1e-4)
    lap = float(nxt.info["telemetry"]["lap_time"])
    assert lap == pytest.approx(5.025, abs=1e-3)
    assert float(nxt.pipeline_state.lap_time) == lap
    assert math.isnan(float(st.pipeline_state.lap_time))


def test_two_at_once_pays_the_first_by_priority(env, jstep, start):
    # Finishing while off track (d = 9 m): +100 paid, not -10, and one flag.
    st = place(env, start, 20.0, d=9.0, vx=20.0, steps=100, distance=3899.5)
    nxt = jstep(env.params, env.track, env.config, st, ZERO5)
    only(nxt, "finish")
    assert float(nxt.metrics["reward_termination"]) == 100.0


def test_standstill_with_brakes_never_backwards(env, jstep, start):
    st = start
    brake = jnp.array([0.0, -1.0, -1.0, -1.0, -1.0])
    for _ in range(60):
        st = jstep(env.params, env.track, env.config, st, brake)
        assert float(st.done) == 0.0, flags(st)
    assert abs(float(st.pipeline_state.distance)) < 1e-3


def test_observation_order_and_scales(env, jstep, start):
    st = place(env, start, 100.0, d=1.0, dyaw=0.05, vx=25.0, vy=0.5)
    nxt = jstep(env.params, env.track, env.config, st, jnp.array([0.3, 1, 1, 1, 1.0]))
    obs = np.asarray(nxt.obs)
    assert obs.shape == (28,) and obs.dtype == np.float32
    tel = {k: np.asarray(v) for k, v in nxt.info["telemetry"].items()}
    ps = nxt.pipeline_state
    car = ps.car
    rays = lidar.scan(env.track, car.x, car.y, car.yaw, ps.s)
    np.testing.assert_allclose(obs[:17], np.asarray(rays) / 300.0, rtol=1e-6)
    np.testing.assert_allclose(obs[17:21], tel["wheel_speed"] / 80.0, rtol=1e-6)
    L = float(env.track.length)
    np.testing.assert_allclose(obs[21], tel["episode_distance"] / L, rtol=1e-6)
    np.testing.assert_allclose(obs[22], tel["angle"] / math.pi, rtol=1e-6)
    np.testing.assert_allclose(obs[23:25], [tel["vx"] / 300.0, tel["vy"] / 300.0])
    np.testing.assert_allclose(obs[25], tel["yaw_rate"] / math.pi, rtol=1e-6)
    np.testing.assert_allclose(obs[26:28], [tel["ax"] / 100.0, tel["ay"] / 100.0])
    # Raw metres with obs_distance_scale="none".
    raw = E.observe(
        env.track,
        env.params,
        ps,
        ps.angle,
        tel["ax"],
        tel["ay"],
        E.EnvConfig(obs_distance_scale="none"),
    )
    assert float(raw[21]) == pytest.approx(float(tel["episode_distance"]), rel=1e-6)


def test_reset_observation_hand_worked(start):
    obs = np.asarray(start.obs)
    # At rest on the centre line of a 2 x 6.5 m road: the side rays (-90, +90 deg)
    # read 6.5 m / 300 = 0.021667; everything after the lidar is 0.
    assert obs[0] == pytest.approx(6.5 / 300.0, abs=0.05 / 300)
    assert obs[16] == pytest.approx(6.5 / 300.0, abs=0.05 / 300)
    np.testing.assert_array_equal(obs[17:], np.zeros(11, np.float32))
    assert float(start.done) == 0.0 and float(start.reward) == 0.0
    assert math.isnan(float(start.info["telemetry"]["lap_time"]))


TELEMETRY = (
    "time episode_distance s d track_pos angle x y yaw vx vy speed yaw_rate ax ay "
    "steer wheel_omega wheel_speed drive_torque brake_torque fz fx fy slip_ratio "
    "slip_angle lap_time"
).split()
WHEEL_KEYS = "wheel_omega wheel_speed drive_torque brake_torque fz fx fy".split()


def test_telemetry_and_metrics_contract(env, jstep, start):
    nxt = jstep(env.params, env.track, env.config, start, jnp.array([0, 1, 1, 1, 1.0]))
    for state in (start, nxt):
        tel = state.info["telemetry"]
        assert set(TELEMETRY) <= set(tel)
        for k, v in tel.items():
            assert v.dtype == jnp.float32, k
            want = (4,) if k in WHEEL_KEYS + ["slip_ratio", "slip_angle"] else ()
            assert v.shape == want, k
        assert set(state.metrics) == set(E.METRICS)
        assert all(v.dtype == jnp.float32 for v in state.metrics.values())
    tel = nxt.info["telemetry"]
    assert float(tel["time"]) == pytest.approx(0.05)
    # ax averaged over the 25 substeps of a launch: positive, at most grip.
    assert 0.0 < float(tel["ax"]) < 20.0
    # State metrics and the observation agree with the telemetry.
    assert float(nxt.obs[26]) == pytest.approx(float(tel["ax"]) / 100.0)


def test_passive_car_telemetry():
    env = E.make_env("passive")
    assert env.action_size == 2
    st = jax.jit(env.reset)(jax.random.PRNGKey(0))
    st = jax.jit(env.step)(st, jnp.array([0.0, 1.0]))
    tel = st.info["telemetry"]
    assert float(tel["gear"]) == 1.0
    assert float(tel["engine_rpm"]) > 1000.0
    assert st.obs.shape == (28,)


def test_wheel_surface_zones(env):
    # s = 10 m (straight, angle 0): half width 6.5 m, border 1 m (left: road-grass
    # edge 0.8 / 0.015 ... as the track file says), then the side. Wheels at
    # y = +-0.84 (front), +-0.80 (rear).
    tr = env.track
    at = lambda v: float(E.trk.interp(tr, v, 10.0))  # noqa: E731
    # d = 6.0: left wheels at 6.84 / 6.80 m (border), right at 5.16 / 5.20 (road).
    surf = E.wheel_surface(env.params, tr, 10.0, 6.0, 0.0)
    mu = np.asarray(surf.friction)
    np.testing.assert_allclose(mu[[0, 2]], at(tr.friction_border_left), rtol=1e-6)
    np.testing.assert_allclose(mu[[1, 3]], at(tr.friction_road), rtol=1e-6)
    # d = 7.0: left wheels at 7.84 / 7.80 m (beyond 7.5: side).
    surf = E.wheel_surface(env.params, tr, 10.0, 7.0, 0.0)
    np.testing.assert_allclose(
        np.asarray(surf.rolling_resistance)[[0, 2]], at(tr.rolling_side_left)
    )
    np.testing.assert_allclose(np.asarray(surf.friction)[[1, 3]], at(tr.friction_road))
    # d = -7.0 mirrors to the right side.
    surf = E.wheel_surface(env.params, tr, 10.0, -7.0, 0.0)
    np.testing.assert_allclose(
        np.asarray(surf.friction)[[1, 3]], at(tr.friction_side_right)
    )


def test_determinism_and_random_starts(env, jreset, jstep):
    cfg = E.EnvConfig(start="random")
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    a = jreset(env.params, env.track, cfg, k1)
    b = jreset(env.params, env.track, cfg, k1)
    c = jreset(env.params, env.track, cfg, k2)
    np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))
    assert float(a.pipeline_state.s) != float(c.pipeline_state.s)
    assert abs(float(a.pipeline_state.angle)) <= cfg.random_heading + 1e-5
    act = jnp.array([0.1, 0.5, 0.5, 0.5, 0.5])
    sa = jstep(env.params, env.track, env.config, a, act)
    sb = jstep(env.params, env.track, env.config, b, act)
    for x, y in zip(
        jax.tree_util.tree_leaves(sa), jax.tree_util.tree_leaves(sb), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_vmap_64_equals_loop(env, jreset, jstep):
    cfg = E.EnvConfig(start="random")
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    acts = jax.random.uniform(jax.random.PRNGKey(4), (64, 5), minval=-1.5, maxval=1.5)
    starts = jax.jit(jax.vmap(lambda k: E.reset(env.params, env.track, cfg, k)))(keys)
    batched = jax.jit(
        jax.vmap(lambda s, a: E.step(env.params, env.track, env.config, s, a))
    )(starts, acts)
    for i in range(0, 64, 9):
        one = jreset(env.params, env.track, cfg, keys[i])
        one = jstep(env.params, env.track, env.config, one, acts[i])
        np.testing.assert_allclose(
            np.asarray(batched.obs[i]), np.asarray(one.obs), rtol=1e-4, atol=1e-5
        )
        assert float(batched.reward[i]) == pytest.approx(float(one.reward), abs=1e-4)


@pytest.fixture(scope="module")
def short_env():
    # Time limit 0.5 s = 10 agent steps.
    return E.make_env(time_limit=0.5)


def test_truncation_is_not_termination(short_env):
    env = short_env
    step = jax.jit(env.step)
    st = jax.jit(env.reset)(jax.random.PRNGKey(0))
    drive = jnp.array([0.0, 0.5, 0.5, 0.5, 0.5])
    for i in range(10):
        st = step(st, drive)
        assert float(st.done) == float(i == 9)
    assert float(st.info["truncation"]) == 1.0
    assert sum(flags(st).values()) == 0.0
    assert float(st.metrics["reward_termination"]) == 0.0


def test_brax_auto_reset_gives_clean_episode(short_env):
    from brax.envs.wrappers import training

    env = training.wrap(short_env, episode_length=1000)
    st = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    first_obs = np.asarray(st.obs)
    step = jax.jit(env.step)
    drive = jnp.tile(jnp.array([0.0, 0.5, 0.5, 0.5, 0.5]), (2, 1))
    for _ in range(9):
        st = step(st, drive)
    assert np.all(np.asarray(st.pipeline_state.distance) > 0.0)
    st = step(st, drive)
    np.testing.assert_array_equal(np.asarray(st.done), [1.0, 1.0])
    ps = st.pipeline_state
    np.testing.assert_array_equal(np.asarray(ps.distance), [0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(ps.steps), [0, 0])
    np.testing.assert_array_equal(np.asarray(ps.episode_reward), [0.0, 0.0])
    assert np.all(np.isnan(np.asarray(ps.lap_time)))
    np.testing.assert_array_equal(np.asarray(st.obs), first_obs)
    # The next step starts a new episode at time 0.05 s.
    st = step(st, drive)
    np.testing.assert_allclose(np.asarray(st.info["telemetry"]["time"]), [0.05, 0.05])


def test_make_env_validates():
    with pytest.raises(ValueError, match="unknown car"):
        E.make_env("rocket")
    with pytest.raises(ValueError, match="brondehatch"):
        E.make_env(track="brondehatch")
    with pytest.raises(ValueError, match="finish_distance"):
        E.make_env(finish_distance=0.0)
    with pytest.raises(ValueError, match="time_limit"):
        E.make_env(time_limit=-1.0)
    with pytest.raises(ValueError, match="time_limit"):
        E.make_env(time_limit=float("nan"))
    with pytest.raises(ValueError, match="unknown environment option"):
        E.make_env(finsh_distance=100.0)
    with pytest.raises(ValueError, match="start"):
        E.make_env(start="flying")
    with pytest.raises(ValueError, match="substeps"):
        E.make_env(substeps=2.5)
    with pytest.raises(ValueError, match="skid_factor"):
        E.make_env(skid_factor=2.0)


def test_env_interface(env):
    assert env.observation_size == 28
    assert env.action_size == 5
    assert isinstance(env.backend, str)
    assert env.dt == pytest.approx(0.05)
    assert env.episode_length == 3000
    assert a4wd_jax.make_env is E.make_env
    # Params and track are pytree leaves of the env: a jitted function of the env
    # traces them.
    leaves = jax.tree_util.tree_leaves(env)
    assert any(x is env.track.x for x in leaves)


def _device_put_replicated(x, devices):
    """jax < 0.10's ``device_put_replicated``, which brax 0.14.2's PPO still calls."""
    return jax.tree_util.tree_map(lambda a: jnp.stack([a] * len(devices)), x)


@pytest.mark.slow
def test_brax_ppo_learns_to_drive_the_env(monkeypatch):
    """brax's own PPO learns something easy on the env: to drive forward. The passive
    car from a standing start, 100-step (5 s) episodes: an untrained policy's
    zero-mean actions roll nowhere and pay Eq. 2's penalty (-4.8 at seed 0); one
    that presses the pedal earns Eq. 1's progress, a metre per metre (48.8 after
    10,240 steps on 2026-12-21). More than 20 above the start is learning, not noise:
    the untrained policy's reward cannot exceed the penalty-free progress of a car
    that barely moves."""
    import functools

    monkeypatch.setattr(
        jax, "device_put_replicated", _device_put_replicated, raising=False
    )

    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    env = E.make_env(car="passive", time_limit=math.inf)
    make_networks = functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=(16,),
        value_hidden_layer_sizes=(16,),
    )
    seen = []
    _, params, _ = ppo.train(
        environment=env,
        num_timesteps=10_240,
        episode_length=100,
        num_envs=32,
        batch_size=32,
        num_minibatches=4,
        unroll_length=10,
        num_updates_per_batch=2,
        network_factory=make_networks,
        learning_rate=3e-3,
        entropy_cost=1e-3,
        num_evals=2,
        num_eval_envs=16,
        seed=0,
        progress_fn=lambda step, m: seen.append(float(m["eval/episode_reward"])),
    )
    assert len(seen) == 2 and all(np.isfinite(seen)), seen
    assert seen[0] < 0.0  # standing still pays the action penalty
    assert seen[-1] > seen[0] + 20.0, seen
    leaves = jax.tree_util.tree_leaves(params)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)


# -- env.step's stages, each called alone ------------------------------------------


def test_integrate_substeps_is_substeps_physics_steps_and_their_mean_acceleration(
    env, start
):
    ps = place(env, start, 100.0, vx=30.0).pipeline_state
    controls = jnp.array([0.1, 0.5, 0.5, 0.5, 0.5])
    surface = E.wheel_surface(env.params, env.track, ps.s, ps.d, ps.angle)
    car1, phys, xs, ys, ax, ay = jax.jit(
        lambda c: E.integrate_substeps(env.params, env.config, c, controls, surface)
    )(ps.car)
    # A second implementation: a Python loop of dynamics.step.
    step = jax.jit(lambda c: dynamics.step(env.params, c, controls, surface))
    car, axs, x_path = ps.car, [], []
    for _ in range(env.config.substeps):
        car, info = step(car)
        axs.append(float(info["ax"]))
        x_path.append(float(car.x))
    assert xs.shape == (env.config.substeps,)
    np.testing.assert_allclose(np.asarray(xs), x_path, rtol=0, atol=1e-4)
    np.testing.assert_allclose(float(car1.vx), float(car.vx), rtol=1e-6)
    np.testing.assert_allclose(float(ax), np.mean(axs), rtol=1e-5, atol=1e-6)
    assert float(phys["ax"]) == pytest.approx(axs[-1], rel=1e-5, abs=1e-6)


def test_fall_back_keeps_the_previous_state_when_the_step_is_not_finite(env, start):
    ps = place(env, start, 50.0, d=1.0, vx=20.0).pipeline_state
    bad = ps.car.replace(vx=jnp.float32(jnp.nan))
    phys = {"ax": jnp.float32(1.0)}
    finite, car1, s1, d1, angle1, ax, ay, phys1 = E.fall_back_if_non_finite(
        env.track, ps, bad, phys, jnp.float32(2.0), jnp.float32(3.0)
    )
    assert not bool(finite)
    assert float(car1.vx) == float(ps.car.vx) and float(s1) == float(ps.s)
    assert float(d1) == float(ps.d) and float(angle1) == float(ps.angle)
    assert (float(ax), float(ay), float(phys1["ax"])) == (0.0, 0.0, 0.0)
    # A finite step passes through, projected: the car's own pose.
    finite, car1, s1, d1, *_ = E.fall_back_if_non_finite(
        env.track, ps, ps.car, phys, jnp.float32(2.0), jnp.float32(3.0)
    )
    assert bool(finite) and float(d1) == pytest.approx(1.0, abs=1e-3)
    assert float(s1) == pytest.approx(50.0, abs=1e-2)


def test_lap_time_is_interpolated_inside_the_crossing_substep(env, start):
    # A car on the straight, 1.0 m short of the finish at 20 m/s: the step covers
    # 1.0 m in 0.05 s, so the line is crossed at 0.5 m, i.e. half way through the
    # step: 100 steps taken before, so t = 100 * 0.05 + 0.025 = 5.025 s.
    n, cfg = env.config.substeps, env.config
    ps = place(env, start, 10.0, vx=20.0).pipeline_state
    ps = ps.replace(
        distance=jnp.float32(cfg.finish_distance - 0.5),
        steps=jnp.int32(100),
        lap_time=jnp.float32(jnp.nan),
    )
    x0, h = float(ps.car.x), float(ps.car.yaw - ps.angle)
    along = np.arange(1, n + 1) * (1.0 / n)  # constant speed: 1.0 m in n substeps
    xs = jnp.asarray(x0 + along * math.cos(h), jnp.float32)
    ys = jnp.asarray(float(ps.car.y) + along * math.sin(h), jnp.float32)
    lap = E.lap_time_at_finish(cfg, ps, xs, ys, jnp.float32(1.0), jnp.bool_(True))
    assert float(lap) == pytest.approx(100 * cfg.dt + 0.5 * cfg.dt, abs=1e-4)
    # Not yet there: NaN kept; already finished: the old time kept.
    short = E.lap_time_at_finish(cfg, ps, xs, ys, jnp.float32(0.4), jnp.bool_(True))
    assert math.isnan(float(short))
    done = ps.replace(lap_time=jnp.float32(3.0))
    kept = E.lap_time_at_finish(cfg, done, xs, ys, jnp.float32(1.0), jnp.bool_(True))
    assert float(kept) == 3.0


def test_terminations_pick_the_first_condition_and_its_reward(env, start):
    cfg = env.config
    ps = place(env, start, 50.0, vx=20.0).pipeline_state
    off = 1.5 * float(env.track.width_left[50])  # track_pos 1.5 > off_track 1.2
    fine = E.terminations(
        env.track, cfg, ps, ps.car, ps.s, ps.d, ps.angle,
        jnp.float32(1.0), jnp.float32(0.2), jnp.bool_(True),
    )  # fmt: skip
    assert not bool(fine[1]) and float(fine[2]) == 0.0
    flags, any_term, r_ter = E.terminations(
        env.track, cfg, ps, ps.car, ps.s, jnp.float32(off), ps.angle,
        jnp.float32(1.0), jnp.float32(0.2), jnp.bool_(True),
    )  # fmt: skip
    i = E.TERMINATIONS.index("off_track")
    assert bool(any_term) and bool(flags[i]) and int(jnp.sum(flags)) == 1
    assert float(r_ter) == cfg.reward_off_track
    # A non-finite step ends with reward_non_finite and no other flag.
    flags, any_term, r_ter = E.terminations(
        env.track, cfg, ps, ps.car, ps.s, jnp.float32(off), ps.angle,
        jnp.float32(1.0), jnp.float32(0.2), jnp.bool_(False),
    )  # fmt: skip
    assert not bool(any_term) and float(r_ter) == cfg.reward_non_finite
