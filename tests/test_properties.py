"""Property-based tests of the env's robustness (SPEC §4.5) and terminations (§1).

Two properties, for the three cars (the fixed split drives the active car's physics
with the pedal cars' two-component action), with hypothesis:

* any action sequence (NaN, +-inf, +-1e30, float32's largest value, denormals and
  ordinary values mixed), from a standing start or a random valid state, keeps every
  output of ``env.step`` finite and never trips ``term_non_finite``; Eq. 2 is charged
  on the action with non-finite entries as 0 and |a| capped at 1e3;
  ``metrics["nonfinite_actions"]`` counts the non-finite entries; and the car is
  driven as by the sanitised action ``clip(where(isfinite(a), a, 0), -1, 1)``
  (docs/environment.md "Action": "NaN/inf entries are treated as 0", "the car is
  driven by clip(a, -1, 1)");
* from random valid states (speeds up to 90 m/s in any direction, any heading
  relative to the track, wheel spins from locked to 3 x free rolling, the CG on the
  road, its border or the side zone, up to and beyond the off-track limit, any step
  count, episode distance and reward) one step is finite, the surface under each
  wheel is the documented zone's, and the reported termination is the one that the
  documented conditions give on the step's result, by priority.

Termination codes (docs/environment.md "Terminations", ``a4wd_jax.env.TERMINATIONS``):
the 0/1 flags ``metrics["term_*"]`` ``finish`` (+100), ``damage``, ``off_track``,
``turned_back``, ``backwards``, ``low_progress`` (-10 each), in that priority, and
``non_finite`` (0, overrides all); at most one is set, and it sets ``done`` = 1 with
``info["truncation"]`` = 0. The time limit (3000 agent steps) is ``done`` = 1 with
``info["truncation"]`` = 1 and no flag.

Each car has one jitted function (module scope, fixed shapes, so it compiles once):
a ``lax.scan`` over ``STEPS`` agent steps whose input state is either a state built
from drawn variables or the previous step's result, stepped with the raw action and
with its sanitised twin (a ``lax.map`` of two, one compiled step).
"""

from __future__ import annotations

import dataclasses
import math

import hypothesis.extra.numpy as hnp
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State
from hypothesis import HealthCheck, Phase, event, given, note, settings

from a4wd_jax import dynamics
from a4wd_jax import env as E  # noqa: N812
from a4wd_jax import track as trk

CARS = ("active", "passive", "fixed_split")
STEPS = 32  # agent steps per example: one sequence, or as many independent states
MAX_SPEED = 90.0  # [m/s]
SETTINGS = settings(
    deadline=None,
    max_examples=25,
    database=None,  # write nothing into the repository
    phases=[Phase.explicit, Phase.generate, Phase.shrink],  # no slow "explain"
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

_F32 = lambda x: float(np.float32(x))  # noqa: E731 (exactly representable)
SPECIAL = [
    math.nan,
    math.inf,
    -math.inf,
    _F32(1e30),
    _F32(-1e30),
    _F32(3.4e38),
    _F32(-3.4e38),
    _F32(1e-40),  # float32 denormal
    _F32(-1e-40),
    0.0,
    1.0,
    -1.0,
]
ACTION_ELEMENT = st.one_of(
    st.sampled_from(SPECIAL),
    st.floats(-1.0, 1.0, width=32),
    st.floats(-5.0, 5.0, width=32),
    st.floats(width=32),  # anything: NaN, inf and subnormals included
)
NAMES = (*E.TERMINATIONS, "non_finite")  # flag order used below
DOCUMENTED_REWARD = np.array([100.0, -10.0, -10.0, -10.0, -10.0, -10.0, 0.0])
OFF_TRACK = E.TERMINATIONS.index("off_track")
ZONES = ("road", "border", "side")

ENVS = {car: E.make_env(car) for car in CARS}
assert ENVS["active"].config == E.EnvConfig()  # the figures below are the defaults


# ------------------------------------------------------------------------------------
# The compiled function (one per car)


def _sanitised(action):
    return jnp.clip(jnp.where(jnp.isfinite(action), action, 0.0), -1.0, 1.0)


def _build(env: E.RacingEnv, x: dict) -> State:
    """A state from drawn variables: Frenet pose, velocity, spins, episode counters."""
    params, track = env.params, env.track
    s, d, angle = x["s"], x["d"], x["angle"]
    # Centre-line point and direction of the segment holding s (as reset does).
    u = jnp.mod(s, track.length) / track.spacing
    i = jnp.floor(u).astype(jnp.int32)
    j = (i + 1) % track.n
    f = u - i
    ex, ey = track.x[j] - track.x[i], track.y[j] - track.y[i]
    heading = jnp.arctan2(ey, ex)
    px = track.x[i] + f * ex - jnp.sin(heading) * d
    py = track.y[i] + f * ey + jnp.cos(heading) * d
    vx = x["speed"] * jnp.cos(x["beta"])
    vy = x["speed"] * jnp.sin(x["beta"])
    omega = vx / params.wheel_radius * x["spin"]
    # The passive car's gear and engine speed follow the mean wheel speed.
    rolling = jnp.mean(omega * params.wheel_radius)
    yaw = trk.wrap_angle(heading + angle)
    car = dynamics.init_state(params, px, py, yaw, rolling)
    car = car.replace(
        vx=vx,
        vy=vy,
        yaw_rate=x["yaw_rate"],
        wheel_omega=omega,
        steer=x["steer"] * params.steer_lock,
        ax=x["ax"],
        ay=x["ay"],
    )
    s1, d1, a1 = E._frenet(track, car, s)
    zero = jnp.float32(0.0)
    ps = E.EnvState(
        car=car,
        s=s1,
        d=d1,
        angle=a1,
        start_s=s1,
        distance=x["distance"],
        steps=x["steps"],
        episode_reward=x["episode_reward"],
        lap_time=jnp.float32(jnp.nan),
    )
    return State(
        pipeline_state=ps,
        obs=jnp.zeros(E.OBSERVATION_SIZE, jnp.float32),
        reward=zero,
        done=zero,
        metrics={name: zero for name in E.METRICS},
        info={"truncation": zero},
    )


def _make_runner(env: E.RacingEnv):
    def run(x, built, actions):
        """x: dict of [STEPS] state variables; built: [STEPS] bool (True: step the
        state built from x[t], False: the previous step's result); actions [STEPS, A].

        Returns (state_in, surface under its wheels, raw step, sanitised twin step),
        each stacked over the steps.
        """
        first = _build(env, jax.tree_util.tree_map(lambda v: v[0], x))

        def body(prev, inputs):
            xt, use_built, action = inputs
            state = jax.tree_util.tree_map(
                lambda a, b: jnp.where(use_built, a, b), _build(env, xt), prev
            )
            ps = state.pipeline_state
            surface = E.wheel_surface(env.params, env.track, ps.s, ps.d, ps.angle)
            pair = jax.lax.map(
                lambda a: env.step(state, a), jnp.stack([action, _sanitised(action)])
            )
            raw = jax.tree_util.tree_map(lambda v: v[0], pair)
            twin = jax.tree_util.tree_map(lambda v: v[1], pair)
            keep = raw.replace(info={"truncation": raw.info["truncation"]})
            return keep, (state, surface, raw, twin)

        _, out = jax.lax.scan(body, first, (x, built, actions))
        return out

    return jax.jit(run)


RUNNERS = {car: _make_runner(env) for car, env in ENVS.items()}


def _run(car, x, built, actions):
    out = RUNNERS[car](
        jax.tree_util.tree_map(jnp.asarray, x), jnp.asarray(built), jnp.asarray(actions)
    )
    return jax.tree_util.tree_map(np.asarray, out)


# ------------------------------------------------------------------------------------
# Drawn inputs

TRACK = ENVS["active"].track
_T = {
    f.name: np.asarray(getattr(TRACK, f.name), np.float64)
    for f in dataclasses.fields(TRACK)
    if f.name not in ("name", "length")
}
LENGTH = float(TRACK.length)
SPACING = float(TRACK.spacing)


def _interp(values: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Periodic linear interpolation of per-sample values (float64)."""
    u = np.mod(s, LENGTH) / SPACING
    i = np.floor(u).astype(int)
    f = u - i
    n = values.shape[0]
    i = i % n
    return values[i] * (1.0 - f) + values[(i + 1) % n] * f


def _side(left, s, name):
    return np.where(
        left, _interp(_T[f"{name}_left"], s), _interp(_T[f"{name}_right"], s)
    )


def _lateral_offset(s, zone, left, frac):
    """[m] a CG offset inside the drawn zone of that side at s (float64).

    road: |d| <= half width; border: up to half width + border; side: from there to
    1.3 half widths, beyond the off-track limit of 1.2 (no border: the side zone).
    """
    half = _side(left, s, "width")
    border = _side(left, s, "border")
    lo = np.select([zone == 0, zone == 1], [0.0, half], half + border)
    hi = np.select([zone == 0, zone == 1], [half, half + border], 1.3 * half)
    hi = np.maximum(hi, lo)
    return np.where(left, 1.0, -1.0) * (lo + frac * (hi - lo))


def _arrays(draw, dtype, elements, shape=(STEPS,)):
    return draw(hnp.arrays(dtype, shape, elements=elements))


@st.composite
def _states(draw):
    """[STEPS] random valid states (see the module docstring) and their zones."""

    def floats(lo, hi, shape=(STEPS,)):
        elements = st.floats(_F32(lo), _F32(hi), width=32)
        return _arrays(draw, np.float32, elements, shape)

    def small_or_any(small, big):
        return st.one_of(
            st.floats(-_F32(small), _F32(small), width=32),
            st.floats(-_F32(big), _F32(big), width=32),
        )

    s = floats(0.0, LENGTH - 0.01)
    zone = _arrays(draw, np.int32, st.integers(0, 2))
    left = _arrays(draw, np.bool_, st.booleans())
    d = _lateral_offset(s.astype(np.float64), zone, left, floats(0.0, 1.0))
    distance = st.one_of(
        st.floats(-100.0, 3800.0, width=32), st.floats(3890.0, 3910.0, width=32)
    )
    steps = st.one_of(
        st.integers(0, 3000), st.sampled_from([0, 499, 500, 501, 2998, 2999])
    )
    x = {
        "s": s,
        "d": d.astype(np.float32),
        "angle": _arrays(draw, np.float32, small_or_any(0.3, math.pi)),
        "speed": floats(0.0, MAX_SPEED),
        "beta": _arrays(draw, np.float32, small_or_any(0.2, math.pi)),
        "yaw_rate": floats(-3.0, 3.0),
        "spin": floats(0.0, 3.0, (STEPS, 4)),  # x free rolling: 0 locked, > 1 spinning
        "steer": floats(-1.0, 1.0),
        "ax": floats(-30.0, 30.0),
        "ay": floats(-30.0, 30.0),
        "distance": _arrays(draw, np.float32, distance),
        "steps": _arrays(draw, np.int32, steps),
        "episode_reward": floats(-50.0, 50.0),
    }
    return x, zone


def _standing():
    """The standing start (s = 0, centre, at rest) in every slot."""
    zeros = np.zeros(STEPS, np.float32)
    x = {k: zeros for k in ("s", "d", "angle", "speed", "beta", "yaw_rate", "steer")}
    x.update(ax=zeros, ay=zeros, distance=zeros, episode_reward=zeros)
    x.update(spin=np.ones((STEPS, 4), np.float32), steps=np.zeros(STEPS, np.int32))
    return x


def _actions(draw, car):
    shape = (STEPS, ENVS[car].action_size)
    return _arrays(draw, np.float32, ACTION_ELEMENT, shape)


# ------------------------------------------------------------------------------------
# Checks (host side, numpy)


def _leaves(tree, prefix):
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        yield prefix + jax.tree_util.keystr(path), np.asarray(leaf)


def _assert_all_finite(state, where):
    """obs, reward, done, metrics, physical state and telemetry are finite.

    ``lap_time`` is NaN by contract until the finish, then a time >= 0.
    """
    ps = state.pipeline_state
    lap = np.asarray(ps.lap_time)
    assert np.all(np.isnan(lap) | (lap >= 0.0)), where
    telemetry = {k: v for k, v in state.info["telemetry"].items() if k != "lap_time"}
    checked = {
        "obs": state.obs,
        "reward": state.reward,
        "done": state.done,
        "truncation": state.info["truncation"],
        "metrics": state.metrics,
        "pipeline_state": ps.replace(lap_time=np.zeros_like(lap)),
        "telemetry": telemetry,
    }
    for name, tree in checked.items():
        for key, leaf in _leaves(tree, name):
            if np.issubdtype(leaf.dtype, np.floating):
                bad = np.argwhere(~np.isfinite(leaf))
                assert bad.size == 0, f"{where}: non-finite {key} at {bad[:5].tolist()}"


def _flags(metrics) -> np.ndarray:
    """[..., 7] termination flags in the order of NAMES."""
    return np.stack([np.asarray(metrics[f"term_{n}"]) for n in NAMES], axis=-1)


def _reason(flags) -> np.ndarray:
    """Index into NAMES of the flag set, -1 where none."""
    return np.where(flags.any(-1), np.argmax(flags, axis=-1), -1)


def _assert_codes_documented(state, where):
    """Flags 0/1, at most one; done, truncation and r_ter consistent with them."""
    flags = _flags(state.metrics)
    done = np.asarray(state.done)
    trunc = np.asarray(state.info["truncation"])
    for name, v in (("flags", flags), ("done", done), ("truncation", trunc)):
        assert np.isin(v, (0.0, 1.0)).all(), f"{where}: {name} {v}"
    terminated = flags.sum(-1)
    assert (terminated <= 1.0).all(), f"{where}: several flags {flags}"
    assert not np.any((terminated > 0) & (trunc > 0)), where
    np.testing.assert_array_equal(done, np.maximum(terminated, trunc), err_msg=where)
    expected = (flags * DOCUMENTED_REWARD).sum(-1)
    r_ter = np.asarray(state.metrics["reward_termination"])
    np.testing.assert_array_equal(r_ter, expected, err_msg=where)
    steps = np.asarray(state.pipeline_state.steps)
    want = ((steps >= 3000) & (terminated == 0)).astype(trunc.dtype)
    np.testing.assert_array_equal(trunc, want, err_msg=f"{where}: time limit")


def _eq2(action: np.ndarray) -> np.ndarray:
    """Eq. 2 as documented: non-finite entries as 0, |a| capped at 1e3."""
    a = np.where(np.isfinite(action), action, 0.0).astype(np.float64)
    a = np.minimum(np.abs(a), 1e3)
    return np.sum((a / 15.0 - 1.2 + 1.0) ** 2, axis=-1)


def _assert_actions_sanitised(raw, twin, actions, where):
    """Counted, charged as documented, and the car driven as by the sanitised twin."""
    counted = (~np.isfinite(actions)).sum(-1).astype(np.float32)
    np.testing.assert_array_equal(raw.metrics["nonfinite_actions"], counted, where)
    np.testing.assert_allclose(
        raw.metrics["reward_action"], _eq2(actions), rtol=1e-5, atol=1e-6, err_msg=where
    )
    # Same physics (to float rounding; angles and arc length compared wrapped).
    periods = {".car.yaw": 2 * math.pi, ".angle": 2 * math.pi, ".s": LENGTH}
    ps_raw = raw.pipeline_state.replace(episode_reward=np.float32(0.0))
    ps_twin = twin.pipeline_state.replace(episode_reward=np.float32(0.0))
    for (key, a), (_, b) in zip(
        _leaves(ps_raw, "pipeline_state"), _leaves(ps_twin, ""), strict=True
    ):
        if not np.issubdtype(a.dtype, np.floating):
            np.testing.assert_array_equal(a, b, err_msg=f"{where}: {key}")
            continue
        diff = np.where(np.isnan(a) & np.isnan(b), 0.0, a.astype(np.float64) - b)
        period = next((p for k, p in periods.items() if key.endswith(k)), None)
        if period is not None:
            diff = np.mod(diff + period / 2, period) - period / 2
        tol = 1e-5 * (1.0 + np.abs(np.nan_to_num(a)))
        assert np.all(np.abs(diff) <= tol), f"{where}: {key} differs by {diff.max()}"
    np.testing.assert_allclose(raw.obs, twin.obs, rtol=1e-4, atol=1e-5, err_msg=where)
    np.testing.assert_allclose(
        raw.metrics["reward_progress"],
        twin.metrics["reward_progress"],
        rtol=1e-5,
        atol=1e-4,
        err_msg=where,
    )
    # Same termination, except low progress: it reads the episode reward, which
    # includes Eq. 2 of the action as received (docs/environment.md "Readings").
    flags, flags_twin = _flags(raw.metrics), _flags(twin.metrics)
    low = NAMES.index("low_progress")
    same = (_reason(flags) != low) & (_reason(flags_twin) != low)
    np.testing.assert_array_equal(flags[same], flags_twin[same], err_msg=where)


def _expected_termination(before, after):
    """The documented conditions (docs/environment.md "Terminations") on a step's
    result.

    Returns ([n] index into TERMINATIONS of the first that holds, -1 for none; [n]
    True where a condition up to that one lies within float tolerance of its bound).
    """
    tel = {k: np.asarray(v, np.float64) for k, v in after.info["telemetry"].items()}
    m = after.metrics
    s, d, angle, vx, vy = (tel[k] for k in ("s", "d", "angle", "vx", "vy"))
    steps = np.asarray(before.pipeline_state.steps) + 1
    ep_pre = (
        np.asarray(before.pipeline_state.episode_reward, np.float64)
        + np.asarray(m["reward_progress"], np.float64)
        - np.asarray(m["reward_action"], np.float64)
    )
    # Damage: a corner of the 4.39 x 1.94 m body (centred on the CG) beyond a barrier.
    cx = 0.5 * 4.39 * np.array([1.0, 1.0, -1.0, -1.0])
    cy = 0.5 * 1.94 * np.array([1.0, -1.0, 1.0, -1.0])
    lat = d[:, None] + cx * np.sin(angle)[:, None] + cy * np.cos(angle)[:, None]
    over_left = lat - _interp(_T["barrier_left"], s)[:, None]
    over_right = -_interp(_T["barrier_right"], s)[:, None] - lat
    damage = np.max(np.maximum(over_left, over_right), axis=1)
    half = _side(d >= 0.0, s, "width")
    kappa = _interp(_T["curvature"], s)
    v_s = (vx * np.cos(angle) - vy * np.sin(angle)) / np.maximum(1.0 - kappa * d, 0.05)
    margins = np.stack(  # > 0 where the condition holds
        [
            tel["episode_distance"] - 3900.0,
            damage,
            np.abs(d) / half - 1.2,
            -np.cos(angle),
            -0.1 - v_s,
            np.where(steps > 500, -ep_pre, -np.inf),
        ],
        axis=1,
    )
    tol = np.array([2e-3, 1e-3, 1e-4, 1e-5, 2e-3, 1e-3])  # float32 results
    holds = margins > tol
    unsure = np.abs(margins) <= tol
    any_holds = holds.any(1)
    first = np.where(any_holds, np.argmax(holds, axis=1), len(E.TERMINATIONS))
    upto = np.arange(len(E.TERMINATIONS))[None, :] <= first[:, None]
    return np.where(any_holds, first, -1), (unsure & upto).any(1)


def _check_step(car, before, raw, twin, actions, where):
    """Everything that holds for every step."""
    _assert_all_finite(raw, where)
    _assert_codes_documented(raw, where)
    got = _reason(_flags(raw.metrics))
    bad = np.flatnonzero(got == NAMES.index("non_finite"))
    assert bad.size == 0, f"{where}: term_non_finite at steps {bad.tolist()}"
    _assert_actions_sanitised(raw, twin, actions, where)
    expected, ambiguous = _expected_termination(before, raw)
    note(f"expected {expected.tolist()}\ngot      {got.tolist()}")
    wrong = np.flatnonzero(~ambiguous & (expected != got))
    assert wrong.size == 0, (
        f"{where}: at steps {wrong.tolist()} the termination is "
        f"{[NAMES[i] if i >= 0 else None for i in got[wrong]]}, the documented "
        f"conditions give {[NAMES[i] if i >= 0 else None for i in expected[wrong]]}"
    )
    # Beyond the off-track limit the episode always ends: off_track, unless the
    # finish or a barrier (higher priority) holds.
    tp = np.asarray(raw.info["telemetry"]["track_pos"])
    beyond = np.abs(tp) > 1.2 + 1e-4
    assert np.isin(got[beyond], (0, 1, OFF_TRACK)).all(), (tp[beyond], got[beyond])
    for code in np.unique(got):
        event(f"{car}: {NAMES[code] if code >= 0 else 'no termination'}")
    if beyond.any():
        event(f"{car}: beyond the off-track limit")


# ------------------------------------------------------------------------------------
# Property 1: arbitrary actions


@pytest.mark.parametrize("car", CARS)
@SETTINGS
@given(data=st.data(), standing=st.booleans())
def test_any_action_sequence_stays_finite(car, data, standing):
    x = _standing() if standing else data.draw(_states(), label="start")[0]
    actions = _actions(data.draw, car)
    note(f"actions:\n{actions}")
    built = np.arange(STEPS) == 0  # a sequence from the first state
    before, _, raw, twin = _run(car, x, built, actions)
    where = f"{car} from {'the standing start' if standing else 'a random state'}"
    _check_step(car, before, raw, twin, actions, where)


# ------------------------------------------------------------------------------------
# Property 2: random valid states


def _expected_surface(params, s, d, angle):
    """Friction and rolling resistance [n, 4] of each wheel's documented zone, the
    zone [n, 4], and True where a wheel lies within 1 mm of a zone boundary."""
    wx = np.asarray(params.wheel_x, np.float64)
    wy = np.asarray(params.wheel_y, np.float64)
    lat = d[:, None] + wx * np.sin(angle)[:, None] + wy * np.cos(angle)[:, None]
    left = lat >= 0.0
    s = np.broadcast_to(s[:, None], lat.shape)
    road = _side(left, s, "width")
    border = road + _side(left, s, "border")
    off = np.abs(lat)
    zone = np.where(off <= road, 0, np.where(off <= border, 1, 2))
    near = (np.abs(off - road) < 1e-3) | (np.abs(off - border) < 1e-3)
    out = []
    for kind in ("friction", "rolling"):
        values = [
            _interp(_T[f"{kind}_road"], s),
            _side(left, s, f"{kind}_border"),
            _side(left, s, f"{kind}_side"),
        ]
        out.append(np.choose(zone, values))
    return out[0], out[1], zone, near


@pytest.mark.parametrize("car", CARS)
@SETTINGS
@given(data=st.data())
def test_random_valid_states_step_as_documented(car, data):
    x, zone = data.draw(_states(), label="states")
    actions = _actions(data.draw, car)
    built = np.ones(STEPS, bool)  # every step from its own built state
    before, surface, raw, twin = _run(car, x, built, actions)
    where = f"{car} from random states"
    ps = before.pipeline_state
    for key, leaf in _leaves(ps.replace(lap_time=np.float32(0.0)), "built state"):
        assert np.isfinite(leaf).all(), key
    _check_step(car, before, raw, twin, actions, where)

    # The surface under each wheel is the documented zone's.
    s, d, angle = (np.asarray(v, np.float64) for v in (ps.s, ps.d, ps.angle))
    mu, rr, wheel_zone, near = _expected_surface(ENVS[car].params, s, d, angle)
    ok = ~near
    # Tolerances: the surfaces are interpolated between samples at a float32 s
    # (zones differ by >= 0.1 in friction, >= 0.005 in rolling resistance).
    np.testing.assert_allclose(np.asarray(surface.friction)[ok], mu[ok], atol=1e-3)
    np.testing.assert_allclose(
        np.asarray(surface.rolling_resistance)[ok], rr[ok], atol=2e-4
    )
    for z in np.unique(wheel_zone):
        event(f"{car}: a wheel on the {ZONES[z]}")
    for z in np.unique(zone):
        event(f"{car}: CG drawn in the {ZONES[z]} zone")
