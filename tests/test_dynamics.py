"""Vehicle dynamics against analytic limits and independent point-mass models.

The reference models here are written from the car's figures with numpy, not with the
package's functions: power balance for the top speed, a point-mass integration for the
acceleration and the braking distance, the steady-state axle limits for cornering.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import cars, dynamics

ACTIVE = cars.active_4wd()
PASSIVE = cars.passive_4wd()
DT = dynamics.DT
G = 9.80665
rollout = jax.jit(dynamics.rollout)


def _np(x):
    return np.asarray(x, dtype=float)


# Reference figures, from the car file's numbers as TORCS derives them
# (TORCS_PHYSICS.md §9), written out again here.
MASS = 1150.0
WHEELBASE = 2.6
STATIC = np.array([2791.22, 2791.22, 2847.61, 2847.61])  # N, 1150 g (0.495, 0.505) / 2
DOWN = np.array([1.11912, 1.63892])  # N s^2/m^2, front and rear axle
DRAG = 0.56161  # kg/m, body + wings
RADIUS = np.array([0.3306, 0.3306, 0.3276, 0.3276])
CAMBER = 1 + 0.05 * np.sin(-18 * np.radians([-4.0, -4.0, -2.5, -2.5]))
ROAD_FRICTION, ROLLING = 1.1, 0.01
PITCH_LEVER = 0.22 + 0.09  # CG height + mean ride height
ROLL_LEVER = 0.09


def mu_eff(F_z):
    # TORCS load sensitivity: 1.6 [0.8 + 0.8 exp(ln(1/4) F_z / (1.2 W_static))].
    return 1.6 * (0.8 + 0.8 * np.exp(np.log(0.25) * F_z / (1.2 * STATIC)))


def grip(F_z, shape=1.0):
    """Tyre force (N) at a value of the magic-formula shape (1 = the peak)."""
    return shape * F_z * mu_eff(F_z) * ROAD_FRICTION * CAMBER


def loads(v, ax=0.0):
    """Per-wheel loads at speed v and longitudinal specific force ax."""
    aero = np.repeat(DOWN, 2) * v * v / 2
    lon = MASS * ax * PITCH_LEVER / WHEELBASE / 2
    return np.maximum(STATIC + aero + np.array([-lon, -lon, lon, lon]), 0.0)


def resistance(v):
    """Drag + rolling resistance (N) at speed v on a flat road."""
    return DRAG * v * v + ROLLING * np.sum(loads(v))


def straight_line(params, controls_row, seconds, speed=0.0):
    n = int(round(seconds / DT))
    controls = jnp.tile(jnp.asarray(controls_row, dtype=jnp.float32), (n, 1))
    state = dynamics.init_state(params, speed=speed)
    return rollout(params, state, controls)


# --------------------------------------------------------------------------------------
# Straight-line acceleration and top speed


@pytest.fixture(scope="module")
def active_launch():
    return straight_line(ACTIVE, [0, 1, 1, 1, 1], 120.0)


@pytest.fixture(scope="module")
def passive_launch():
    return straight_line(PASSIVE, [0, 1], 120.0)


def test_active_top_speed_matches_power_balance(active_launch):
    _, info = active_launch
    # Above the base speed each motor gives 379.504 kW / 4: solve
    # 379504 = v (DRAG v^2 + ROLLING * loads(v)) by bisection.
    lo, hi = 50.0, 120.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if mid * resistance(mid) < 379504.4 else (lo, mid)
    v_top = lo
    top = _np(info["vx"])[-1]
    assert top == pytest.approx(v_top, rel=0.02)
    print(f"active top speed {top * 3.6:.1f} km/h, power balance {v_top * 3.6:.1f}")


def test_active_zero_to_hundred_within_point_mass_bounds_and_the_spin_gap(
    active_launch,
):
    """0-100 km/h against a point mass, with the one known gap measured, not slack.

    The point mass (below) bounds the launch of a car whose tyres push the body with
    what its wheels push the road. The model's linearly implicit wheel spin does not
    quite: each wheel is slowed by ``F_t + k (w' - w)`` while the body gets ``F_t``
    (the force at the step's start), so while the slips grow the body receives less
    impulse than the wheels deliver. That ratio is measured from the rollout's own
    spin balance (``(T_d - I dw/dt) / R`` per wheel) and may stretch the time to
    100 km/h by at most ``1 / ratio`` (the same force history, delivered slower).
    Measured: 2.146 s against 2.03-2.11 s, ratio 0.933 (2026-12-21).
    """
    _, info = active_launch
    vx = _np(info["vx"])
    k = int(np.argmax(vx >= 100 / 3.6))
    t_sim = k * DT

    def point_mass(shape_front):
        # Per-wheel force: the motor (1470.2 N m up to 64.5 rad/s, 94.876 kW above)
        # capped by grip; with shape 1 the front wheels transmit up to the peak
        # (a lower bound on the time), with shape 0.8783 (the pro-level sliding value
        # at the 1.5 slip cap) they spin and slide (an upper bound). The wheels' spin
        # inertia (1.3469 / 1.2954 kg m^2) adds sum(I / R^2) = 48.8 kg to the mass.
        inertia = np.array([1.3469, 1.3469, 1.2954, 1.2954])
        mass = MASS + np.sum(inertia / RADIUS**2)
        v, t, ax = 0.0, 0.0, 0.0
        while v < 100 / 3.6:
            omega = v / RADIUS
            torque = np.minimum(1470.21875, 94876.1 / np.maximum(omega, 1e-9))
            for _ in range(3):
                F_z = loads(v, ax)
                cap = grip(F_z, np.array([shape_front] * 2 + [1.0] * 2))
                force = np.sum(np.minimum(torque / RADIUS, cap)) - resistance(v)
                ax = force / mass
            v += ax * 1e-3
            t += 1e-3
        return t

    inertia = np.array([1.3469, 1.3469, 1.2954, 1.2954])
    w = _np(info["wheel_omega"])
    w_prev = np.vstack([np.zeros(4), w[:-1]])
    delivered = (_np(info["drive_torque"]) - inertia * (w - w_prev) / DT) / RADIUS
    ratio = float(np.sum(_np(info["fx"])[:k]) / np.sum(delivered[:k]))
    fast, slow = point_mass(1.0), point_mass(0.8783)
    print(
        f"active 0-100 km/h {t_sim:.3f} s (point mass {fast:.3f}..{slow:.3f} s; "
        f"body/wheel impulse {ratio:.3f})"
    )
    assert 0.9 < ratio <= 1.0  # the gap is the spin step's, and it is this small
    assert fast <= t_sim <= slow / ratio


def test_passive_top_speed_matches_power_balance_and_shifts(passive_launch):
    _, info = passive_launch
    rpm = np.array([0, 1000, 2000, 3000, 4000, 5000, 6000, 7000, 8000, 9000, 10000.0])
    torque = np.array(
        [91, 287, 377, 455, 492, 517, 501, 492, 453, 333.98, 185.10], dtype=float
    )
    ratios = np.array([3.5, 2.6, 1.9, 1.54, 1.25, 1.05]) * 3.25

    def drive_power(v):
        # Best gear below the 8500 rpm limiter; engine speed from the mean wheel spin.
        omega_e = np.mean(v / RADIUS) * ratios
        w_rpm = omega_e * 60 / (2 * math.pi)
        power = np.interp(w_rpm, rpm, torque) * omega_e
        return np.max(np.where(w_rpm <= 8500, power, 0.0))

    speeds = np.arange(40.0, 100.0, 0.01)
    surplus = np.array([drive_power(v) - v * resistance(v) for v in speeds])
    v_top = speeds[np.nonzero(surplus > 0)[0][-1]]
    top = _np(info["vx"])[-1]
    assert top == pytest.approx(v_top, rel=0.02)
    gear = _np(info["gear"])
    changes = gear[np.nonzero(np.diff(gear))[0] + 1]
    # Full throttle from rest: six gears, each once, in order.
    np.testing.assert_array_equal(changes, [2, 3, 4, 5, 6])
    assert gear[0] == 1 and gear[-1] == 6
    assert np.max(_np(info["engine_rpm"])) <= 8500 * 1.01
    t100 = np.argmax(_np(info["vx"]) >= 100 / 3.6) * DT
    print(
        f"passive top {top * 3.6:.1f} km/h (power balance {v_top * 3.6:.1f}), "
        f"0-100 km/h {t100:.2f} s"
    )


# --------------------------------------------------------------------------------------
# Braking


def braking_distance_point_mass(v0):
    """Point-mass stop from v0 with full brakes, no ABS.

    Per wheel the brake torque (5848.2 / 2163.15 N m) holds the wheel at the slip where
    the tyre returns it, unless it exceeds the tyre's peak: then the wheel locks and
    slides with the magic formula's value at slip 1 (0.905626).
    """
    brake = np.array([5848.2, 5848.2, 2163.15, 2163.15]) / RADIUS
    v, x, ax, dt = v0, 0.0, 0.0, 1e-4
    while v > 0:
        for _ in range(3):
            F_z = loads(v, ax)
            force = np.where(brake < grip(F_z), brake, grip(F_z, 0.905626))
            ax = -(np.sum(force) + resistance(v)) / MASS
        v += ax * dt
        x += max(v, 0.0) * dt
    return x


def test_full_braking_from_200_kmh_locks_and_stops():
    v0 = 200 / 3.6
    state, info = straight_line(ACTIVE, [0, -1, -1, -1, -1], 6.0, speed=v0)
    vx = _np(info["vx"])
    omega = _np(info["wheel_omega"])
    stopped = np.nonzero(vx < 1e-3)[0]
    assert stopped.size, "the car did not stop in 6 s"
    # The front wheels lock within 0.15 s (the brake must first stop the wheel's spin:
    # (5848 - ~3300) N m / 1.35 kg m^2 takes 168 rad/s to 0 in ~0.09 s), the rears
    # once the speed (and with it the downforce) drops.
    assert np.all(omega[75 : stopped[0], :2] == 0.0)
    assert np.any(np.all(omega == 0.0, axis=1))
    # Brakes never spin a wheel backwards, and the car stays stopped.
    assert np.all(omega >= 0.0)
    assert np.all(np.abs(vx[stopped[0] :]) < 1e-3)
    distance = float(state.x)
    reference = braking_distance_point_mass(v0)
    assert distance == pytest.approx(reference, rel=0.05)
    print(f"200-0 km/h: {distance:.1f} m (point mass {reference:.1f} m)")


def test_passive_car_brakes_to_standstill():
    state, info = straight_line(PASSIVE, [0, -1], 6.0, speed=200 / 3.6)
    assert abs(float(state.vx)) < 1e-3
    assert np.all(_np(info["wheel_omega"]) >= 0.0)


# --------------------------------------------------------------------------------------
# Cornering


def cornering_limit(v):
    """Steady-state lateral limit (m/s^2) at speed v from the axle capacities.

    Axle loads with downforce; lateral transfer 0.09 m lever, split by roll stiffness
    (tracks 1.68 / 1.60 m, equal springs); in a steady turn the front axle carries
    m ay b / L and the rear m ay a / L, so the limit is the weaker axle's.
    """
    share = np.array([1.68**2, 1.60**2]) / (1.68**2 + 1.60**2)
    track = np.array([1.68, 1.60])
    a, b = 1.313, 1.287
    ay = 10.0
    for _ in range(50):
        lat = share * MASS * ay * ROLL_LEVER / track
        F_z = loads(v) + np.array([-lat[0], lat[0], -lat[1], lat[1]])
        cap = grip(F_z)
        front = (cap[0] + cap[1]) * WHEELBASE / (MASS * b)
        rear = (cap[2] + cap[3]) * WHEELBASE / (MASS * a)
        ay = min(front, rear)
    return ay


def test_ramp_steer_peak_lateral_acceleration():
    v_ref = 30.0
    n = int(6.0 / DT)

    def body(state, i):
        # Steering ramps 0 -> full left in 6 s; a speed controller on all four
        # torques holds 30 m/s.
        steer = i / n
        torque = jnp.clip(0.5 * (v_ref - state.vx), -1.0, 1.0)
        controls = jnp.stack([steer, torque, torque, torque, torque])
        return dynamics.step(ACTIVE, state, controls)

    run = jax.jit(lambda s: jax.lax.scan(body, s, jnp.arange(n, dtype=jnp.float32)))
    _, info = run(dynamics.init_state(ACTIVE, speed=v_ref))
    ay = _np(info["ay"])
    speed = _np(info["speed"])
    limit = cornering_limit(v_ref)
    peak = ay.max()
    assert peak == pytest.approx(limit, rel=0.10)
    # A left turn: lateral specific force and yaw rate positive.
    assert ay[n // 2] > 0 and _np(info["yaw_rate"])[n // 2] > 0
    assert abs(speed[n // 4] - v_ref) < 1.0
    print(f"ramp steer at 30 m/s: peak ay {peak:.2f} m/s^2, axle limit {limit:.2f}")


# --------------------------------------------------------------------------------------
# Standstill, robustness, signs


@pytest.mark.parametrize("params", [ACTIVE, PASSIVE], ids=["active", "passive"])
def test_standstill_for_ten_seconds(params):
    n_act = dynamics.action_size(params)
    state, info = straight_line(params, [0.0] * n_act, 10.0)
    for name in ("x", "y", "yaw", "vx", "vy", "yaw_rate"):
        assert abs(float(getattr(state, name))) < 1e-6, name
    assert np.all(_np(info["wheel_omega"]) == 0.0)
    brake = [0.0] + [-1.0] * (n_act - 1)
    state, info = straight_line(params, brake, 2.0)
    assert np.all(_np(info["wheel_omega"]) == 0.0)
    assert abs(float(state.x)) < 1e-6


def test_signs_when_driving():
    _, info = straight_line(ACTIVE, [0, 1, 1, 1, 1], 1.0)
    # Driving: wheels turn faster than the car moves, slip ratio and fx positive.
    assert np.all(_np(info["slip_ratio"])[100:] > 0)
    assert np.all(_np(info["fx"])[100:] > 0)
    assert np.all(_np(info["ax"])[100:] > 0)
    # Load moves rearwards under acceleration.
    fz = _np(info["fz"])[-1]
    assert fz[2] > STATIC[2] and fz[0] < STATIC[0] + DOWN[0] * _np(info["vx"])[-1] ** 2


def test_sideways_slide_stays_finite_and_stops():
    state = dynamics.init_state(ACTIVE).replace(vy=jnp.float32(20.0))
    controls = jnp.zeros((2000, 5))
    state, info = rollout(ACTIVE, state, controls)
    for value in info.values():
        assert np.all(np.isfinite(_np(value)))
    assert abs(float(state.vy)) < 0.05 and abs(float(state.vx)) < 0.5
    # A car sliding left is pushed right: ay < 0 at the start.
    assert _np(info["ay"])[1] < -5.0


@pytest.mark.parametrize("params", [ACTIVE, PASSIVE], ids=["active", "passive"])
def test_random_controls_stay_finite(params):
    n_env, n_agent_steps, substeps = 64, 64, 25  # 64 * 64 * 25 = 102,400 steps
    n_act = dynamics.action_size(params)
    key = jax.random.PRNGKey(1)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    speeds = jax.random.uniform(k1, (n_env,), minval=0.0, maxval=80.0)
    state = jax.vmap(lambda v: dynamics.init_state(params, speed=v))(speeds)
    state = state.replace(
        vy=jax.random.normal(k2, (n_env,)) * 5.0,
        yaw_rate=jax.random.normal(k3, (n_env,)),
    )
    actions = jax.random.uniform(
        k4, (n_agent_steps, n_env, n_act), minval=-1.0, maxval=1.0
    )
    controls = jnp.repeat(actions, substeps, axis=0)  # held for an agent step

    def run(state, controls):
        def body(s, c):
            s, info = jax.vmap(dynamics.step, in_axes=(None, 0, 0))(params, s, c)
            finite = jnp.all(
                jnp.stack(
                    [jnp.all(jnp.isfinite(v)) for v in jax.tree_util.tree_leaves(info)]
                )
            )
            return s, finite

        return jax.lax.scan(body, state, controls)

    state, finite = jax.jit(run)(state, controls)
    assert bool(jnp.all(finite))
    leaves = jax.tree_util.tree_leaves(state)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)


# --------------------------------------------------------------------------------------
# Transformations: jit, vmap, grad


def _assert_trees_close(a, b, rtol=1e-9, atol=1e-9):
    for x, y in zip(
        jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True
    ):
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol)


# In float64, so that rounding (which float32 amplifies in slip differences such as
# omega R - v) cannot hide a real difference between the transformed functions.


def test_jit_equals_eager():
    with jax.enable_x64(True):
        for params, controls in (
            (cars.active_4wd(), [0.4, 0.8, -0.2, 1.0, 0.3]),
            (cars.passive_4wd(), [-0.3, 0.7]),
        ):
            state = dynamics.init_state(params, speed=20.0)
            state = state.replace(yaw_rate=jnp.float64(0.3), vy=jnp.float64(-1.0))
            controls = jnp.asarray(controls, dtype=jnp.float64)
            jit_step = jax.jit(dynamics.step)
            for _ in range(3):
                eager = dynamics.step(params, state, controls)
                jitted = jit_step(params, state, controls)
                _assert_trees_close(eager, jitted)
                state = eager[0]


@pytest.mark.parametrize("name", ["active", "passive"])
def test_vmap_equals_loop(name):
    with jax.enable_x64(True):
        params = cars.make(name)
        n_act = dynamics.action_size(params)
        speeds = jnp.array([0.0, 5.0, 30.0, 70.0])
        controls = jax.random.uniform(
            jax.random.PRNGKey(2), (4, 50, n_act), minval=-1, maxval=1
        ).astype(jnp.float64)
        states = jax.vmap(lambda v: dynamics.init_state(params, speed=v))(speeds)
        batched = jax.jit(jax.vmap(dynamics.rollout, in_axes=(None, 0, 0)))
        final_b, info_b = batched(params, states, controls)
        single = jax.jit(dynamics.rollout)
        for i in range(4):
            state = dynamics.init_state(params, speed=speeds[i])
            final, info = single(params, state, controls[i])
            row = jax.tree_util.tree_map(lambda x, i=i: x[i], (final_b, info_b))
            _assert_trees_close((final, info), row)


def test_gradient_of_speed_matches_finite_difference_float64():
    with jax.enable_x64(True):
        params = cars.active_4wd()

        def speed_after_one_second(torque):
            controls = jnp.zeros((500, 5), dtype=jnp.float64).at[:, 1:].set(torque)
            state, _ = dynamics.rollout(params, dynamics.init_state(params), controls)
            return state.vx

        f = jax.jit(speed_after_one_second)
        grad = float(jax.jit(jax.grad(speed_after_one_second))(0.3))
        h = 1e-4
        fd = (float(f(0.3 + h)) - float(f(0.3 - h))) / (2 * h)
        assert np.isfinite(grad)
        assert grad == pytest.approx(fd, rel=0.02)
        # Sanity: 1 s of 0.3 * 1470 N m on four wheels; the speed is nearly linear in
        # the torque below the grip limit, so d v / d torque ~ v / torque.
        assert grad == pytest.approx(float(f(0.3)) / 0.3, rel=0.1)


@pytest.mark.parametrize(
    ("speed", "action"),
    [
        (0.0, [0.0, 0.0, 0.0, 0.0, 0.0]),
        (0.0, [0.1, -0.5, -0.5, -0.5, -0.5]),
        (40.0, [0.0, -0.9, -0.9, -0.9, -0.9]),
        (40.0, [0.5, 0.9, 0.9, 0.9, 0.9]),
    ],
    ids=["standstill", "standstill-braking", "locked-wheels", "wheelspin"],
)
def test_gradients_finite(speed, action):
    state = dynamics.init_state(ACTIVE, speed=speed)

    def loss(a):
        controls = jnp.tile(a, (100, 1))
        final, info = dynamics.rollout(ACTIVE, state, controls)
        return (
            final.vx
            + final.vy
            + final.yaw_rate
            + jnp.sum(final.wheel_omega)
            + jnp.sum(info["slip_angle"])
            + jnp.sum(info["slip_ratio"])
        )

    grad = jax.jit(jax.grad(loss))(jnp.asarray(action, dtype=jnp.float32))
    assert np.all(np.isfinite(_np(grad)))
