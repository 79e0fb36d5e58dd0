"""g-g-v envelopes trimmed from the cars' own models and the QSS lap (issue 12)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import cars, dynamics, envelopes, qss

G = 9.80665


@pytest.fixture(scope="module")
def active():
    return envelopes.compute_envelope(
        "active", speeds=[10.0, 30.0, 60.0], n_lateral=3, keep_points=True
    )


@pytest.fixture(scope="module")
def passive():
    return envelopes.compute_envelope(
        "passive", speeds=[10.0, 30.0], n_lateral=3, keep_points=True
    )


def _hold_error(point):
    a_t, a_n = envelopes.hold(point, duration=0.05)
    err = np.hypot(a_t.mean() - point.a_t, a_n.mean() - point.a_n)
    return err / max(np.hypot(point.a_t, point.a_n), 1.0)


def test_trimmed_points_hold_in_simulation(active, passive):
    """Each trimmed state, stepped with its controls for 0.05 s, keeps (a_t, a_n)."""
    points = active[1][::3] + passive[1][::3]
    errors = [_hold_error(p) for p in points]
    worst = int(np.argmax(errors))
    print(f"{len(points)} points, worst {errors[worst]:.4f} at {points[worst]}")
    assert max(errors) < 0.02


def test_lateral_limit_agrees_with_ramp_steer(active, passive):
    """About 2.1 g at 30 m/s (ramp steer 20.8, axle limit 21.4 m/s^2, test_dynamics)."""
    for env in (active[0], passive[0]):
        a_y = env.lateral_limit(30.0)
        print(env.car, a_y)
        assert 20.0 < a_y < 22.0
        i = int(np.argmin(np.abs(env.v - 30.0)))
        # At the lateral limit a single a_t remains (driving = braking limit), a
        # coasting one: drag alone takes 0.44 m/s^2 at 30 m/s (the tyres' lateral
        # forces at the body slip, the steered wheels and the passive car's engine
        # braking more), and it is far from the straight-line braking limit.
        assert env.a_x_max[i, -1] == pytest.approx(env.a_x_min[i, -1], abs=0.1)
        assert 0.5 * env.a_x_min[i, 0] < env.a_x_max[i, -1] < -0.44
        assert np.all(env.a_x_min[i] < env.a_x_max[i] + 1e-9)


def test_lateral_limit_is_at_least_the_constant_speed_one():
    """a_t free can only add lateral grip to the constant-speed limit (a_t >= 0)."""
    trim = envelopes._trim_for("active")
    v = 55.0
    starts = [trim.start(v, g, "lat") for g in (14.7, 7.4)]
    free = envelopes._best(trim, v, "lat", envelopes._LATERAL_FLOOR, starts)
    steady = envelopes._best(trim, v, "lat", 0.0, starts)
    assert free[1][7] > steady[1][7] and free[2][0] < 0.0 <= steady[2][0] + 1e-6


@pytest.mark.parametrize("name, km_h", [("active", 307.8), ("passive", 302.3)])
def test_top_speed_where_drive_equals_drag(name, km_h):
    """Top speeds of tests/test_dynamics.py's launches (307.8 / 302.3 km/h)."""
    v = envelopes.top_speed(name, lo=82.0, hi=87.0, tol=0.1)
    print(name, v * 3.6)
    assert abs(v * 3.6 - km_h) / km_h < 0.01


def test_qss_on_a_circle_is_the_analytic_lap(active):
    env = active[0]
    R = 60.0
    # Constant speed on a circle: the largest v whose a_y = v^2 / R still allows
    # a_t >= 0 (the driving limit's zero crossing; at a_y,max only coasting
    # remains), by bisection on the envelope's own table
    lo, hi = 1.0, 60.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        ok = mid * mid / R < env.lateral_limit(mid) and (
            env.drive_limit(mid, mid * mid / R) >= 0.0
        )
        lo, hi = (mid, hi) if ok else (lo, mid)
    v = 0.5 * (lo + hi)
    s = np.arange(0.0, 2 * np.pi * R, 1.0)
    lap = qss.qss_profile(env, s, np.full_like(s, 1.0 / R), v_start=None)
    assert np.allclose(lap["v"], v, rtol=1e-3)
    assert lap["lap_time"] == pytest.approx(2 * np.pi * R / v, rel=2e-3)


def _slip_held_run(v0, v1, sign):
    """Time [s] from v0 to v1 of the active car driving (sign +1: traction control)
    or braking (sign -1: ABS) on all four wheels with the slip held near the
    tyre's peak (0.9 of it)."""
    params = cars.make("active")
    s_peak = envelopes.peak_slip(params)
    n = 2000

    def body(state, _):
        omega_r = state.wheel_omega * params.wheel_radius
        kappa = (omega_r - state.vx) / jnp.sqrt(state.vx**2 + params.slip_speed**2)
        use = jnp.clip(1.0 - 40.0 * (sign * kappa - 0.9 * s_peak), 0.0, 1.0)
        state, info = dynamics.step(
            params, state, jnp.concatenate([jnp.zeros(1), sign * use])
        )
        return state, info["vx"]

    state = dynamics.init_state(params, speed=v0)
    _, vx = jax.jit(lambda s: jax.lax.scan(body, s, None, length=n))(state)
    vx = sign * np.asarray(vx)  # increasing either way, for np.interp
    return float(np.interp(sign * v1, vx, np.arange(1, n + 1) * dynamics.DT))


def test_qss_straight_acceleration_matches_simulation(active):
    env = envelopes.compute_envelope(
        "active", speeds=[10.0, 15.0, 20.0, 25.0, 30.0], n_lateral=2
    )
    s = np.arange(0.0, 400.0, 0.5)
    lap = qss.qss_profile(env, s, np.zeros_like(s), v_start=10.0)
    i = int(np.argmax(lap["v"] >= 28.0))  # the profile stops at the grid's top
    t_qss = float(np.interp(28.0, lap["v"][i - 1 : i + 1], lap["t"][i - 1 : i + 1]))
    t_sim = _slip_held_run(10.0, 28.0, 1.0)
    print(f"10 -> 28 m/s: QSS {t_qss:.3f} s, simulated {t_sim:.3f} s")
    assert t_qss == pytest.approx(t_sim, rel=0.02)


def test_qss_straight_braking_matches_simulation():
    """The QSS backward pass on a straight against an ABS stop, 28 -> 10 m/s."""
    env = envelopes.envelope("active")  # the shipped full grid
    s = np.arange(0.0, 600.0, 0.5)
    lap = qss.qss_profile(env, s, np.zeros_like(s), v_start=28.0, v_end=10.0)
    v, t = lap["v"], lap["t"]
    top = int(np.argmax(v))  # accelerates from 28, then brakes to 10 at the end
    fall_v, fall_t = v[top:][::-1], t[top:][::-1]  # increasing v for np.interp
    t_qss = float(t[-1] - np.interp(28.0, fall_v, fall_t))
    t_sim = _slip_held_run(28.0, 10.0, -1.0)
    print(f"28 -> 10 m/s: QSS {t_qss:.3f} s, simulated {t_sim:.3f} s")
    assert t_qss == pytest.approx(t_sim, rel=0.02)


def test_standing_start_and_cache_key(tmp_path, monkeypatch, active):
    env = active[0]
    s = np.arange(0.0, 500.0, 1.0)
    lap = qss.qss_profile(env, s, np.zeros_like(s), v_start=0.0)
    assert lap["v"][0] == 0.0 and np.all(np.diff(lap["v"]) >= -1e-9)
    assert np.isfinite(lap["lap_time"])
    k1 = envelopes.params_key("active")
    changed = cars.make("active").replace(mass=jnp.float32(1200.0))
    assert envelopes.params_key("active", changed) != k1
    assert envelopes.params_key("active", speeds=(1.0,)) != k1


def test_a_new_grid_trims_only_its_new_speeds(tmp_path, monkeypatch, active):
    """Rows are independent: the fixture's rows at 10 and 30 m/s plus a row trimmed
    at 20 equal the grid (20, 30) trimmed at once; :func:`envelopes.envelope`
    finds the old table by its key and trims only the new speed."""
    full = envelopes.compute_envelope("active", speeds=[20.0, 30.0], n_lateral=3)
    merged = envelopes.compute_envelope(
        "active", speeds=[20.0, 30.0], n_lateral=3, reuse=active[0]
    )
    for a, b in zip(full.arrays(), merged.arrays(), strict=True):
        np.testing.assert_array_equal(a, b)

    shipped, cache = tmp_path / "shipped", tmp_path / "cache"
    shipped.mkdir()
    monkeypatch.setattr(envelopes, "SHIPPED_DIR", shipped)
    monkeypatch.setenv("A4WD_CACHE", str(cache))
    monkeypatch.setattr(envelopes, "_MEMORY", {})
    old = active[0]
    key = envelopes.params_key(
        "active", speeds=tuple(float(v) for v in old.v), n_lateral=3
    )
    envelopes.save_envelope(old, shipped / envelopes.envelope_file("active", key))
    # A table whose name does not match its grid's key is never reused.
    envelopes.save_envelope(
        full,
        shipped / envelopes.envelope_file("active", "0" * 16),  # sorts first
    )
    trimmed = []
    row = envelopes._envelope_row
    monkeypatch.setattr(
        envelopes,
        "_envelope_row",
        lambda trim, v, fraction: trimmed.append(v) or row(trim, v, fraction),
    )
    env = envelopes.envelope("active", speeds=(20.0, 30.0, 60.0), n_lateral=3)
    assert trimmed == [20.0]
    np.testing.assert_array_equal(env.a_x_max[0], full.a_x_max[0])
    np.testing.assert_array_equal(env.a_x_max[1:], old.a_x_max[1:])
    with pytest.raises(ValueError, match="lateral fractions"):
        envelopes.compute_envelope("active", speeds=[20.0], n_lateral=4, reuse=old)
    # A truncated table (a writer killed mid-write) is passed over, not fatal.
    (cache / envelopes.envelope_file("active", "f" * 16)).write_bytes(b"PK\x03")
    monkeypatch.setattr(envelopes, "_MEMORY", {})
    trimmed.clear()
    # (20, 30) is not on disk under its key; the cached (20, 30, 60) holds both rows
    # (an int speed keys as its float).
    env = envelopes.envelope("active", speeds=(20, 30.0), n_lateral=3)
    assert trimmed == [] and not list(cache.glob(".*"))
    np.testing.assert_array_equal(env.a_x_min, full.a_x_min)


def test_shipped_envelope_is_the_default_table_or_none(monkeypatch):
    """The shipped table of the default car is what `envelope` reads; a car that no
    table was shipped for gives None, not a trim (which would take minutes)."""
    monkeypatch.setattr(envelopes, "_MEMORY", {})
    shipped = envelopes.shipped_envelope("active")
    assert shipped is not None
    for a, b in zip(
        shipped.arrays(), envelopes.envelope("active").arrays(), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    monkeypatch.setattr(
        envelopes,
        "compute_envelope",
        lambda *a, **k: pytest.fail("shipped_envelope trimmed"),
    )
    odd = cars.make("active", skid_factor=0.7)
    assert envelopes.shipped_envelope("active", odd) is None


def test_one_point_lookup_is_the_array_lookup_bit_for_bit():
    """The QSS pass's single-point path (``Envelope._lookup_one``) against the array
    path on the same points, bit for bit: inside the grid, below its first and past
    its last speed, at and beyond the lateral limit, for both signs of a_y; and at
    the grid's nodes with a_y = 0 the table's own entries (t = 0, f = 0: w = 1)."""
    env = envelopes.envelope("active")
    rng = np.random.default_rng(7)
    v = np.concatenate(
        [rng.uniform(-5.0, env.v[-1] + 20.0, 400), env.v, [env.v[0], env.v[-1]]]
    )
    a_y_max = env.lateral_limit(np.clip(v, env.v[0], env.v[-1]))
    a_y = a_y_max * rng.uniform(-1.3, 1.3, v.size)
    a_y[-2:] = [a_y_max[-2], -a_y_max[-1]]  # exactly at the limit: f = 1
    pairs = ((env.a_x_max, env.drive_limit), (env.a_x_min, env.brake_limit))
    for table, limit in pairs:
        many = limit(v, a_y)
        one = np.array([limit(float(x), float(y)) for x, y in zip(v, a_y, strict=True)])
        assert many.tobytes() == one.tobytes()
        nodes = [limit(float(x), 0.0) for x in env.v[:-1]]
        assert nodes == [float(x) for x in table[:-1, 0]]
