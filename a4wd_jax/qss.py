"""The QSS lap (SPEC §7) and laps read against a car's g-g-v envelope.

**QSS lap.** The forward-backward speed profile along a path of given curvature:
the lateral speed limit ``v^2 |kappa| = a_y,max(v)``, then a forward pass with the
envelope's driving limit and a backward pass with its braking limit, both at
``a_y = v^2 kappa``; the standing start from 0 m/s, the flying lap periodic
(`qss_profile`, `qss_lap`, `qss_telemetry`). The envelopes are
`a4wd_jax.envelopes`'s.

It is a reference, not a strict bound: it ignores transients, yaw dynamics, gear
shifts' torque cuts and the steering rate.

**Laps against the envelope.** `quasi_steady` keeps a lap's samples near a steady
state (small jerk, yaw, wheel and body-slip accelerations, little energy handed from
the spinning wheels to the road: `driveline_release`), `envelope_scale` says how
far inside (< 1) or outside (> 1) the envelope each lies, `lap_outside_envelope`
lists the quasi-steady samples beyond it.
"""

from __future__ import annotations

import numpy as np

from a4wd_jax import cars, dynamics, raceline, track
from a4wd_jax import powertrain as pt
from a4wd_jax.envelopes import Envelope, envelope


def lateral_speed_limit(env: Envelope, curvature) -> np.ndarray:
    """[m/s] the largest v with v^2 |kappa| <= a_y,max(v) (the grid's top if none)."""
    v = np.linspace(env.v[0], env.v[-1], 20001)
    h = env.lateral_limit(v) / (v * v)  # decreasing in v
    k = np.abs(np.asarray(curvature, float))
    return np.where(k <= h[-1], v[-1], np.interp(k, h[::-1], v[::-1]))


def qss_profile(
    env: Envelope, s, curvature, v_start: float | None = 0.0, v_end: float | None = None
) -> dict:
    """The forward-backward QSS speed profile on a path.

    Args:
      env: the car's envelope.
      s: [N] m, increasing distances along the path; curvature: [N] 1/m there.
      v_start: [m/s] speed at s[0] (0: the standing start); None: a flying
        (periodic) lap, where s[-1] + (s[1] - s[0]) wraps to s[0].
      v_end: [m/s] an upper bound on the speed at s[-1] (None: free).

    Returns:
      dict of arrays over the N points: ``s, v, a_x, a_y, t`` (time since s[0]) and
      ``lap_time`` (float: to s[-1]; periodic: one full lap).
    """
    s = np.asarray(s, float)
    k = np.asarray(curvature, float)
    n = len(s)
    periodic = v_start is None
    if periodic:
        ds0 = s[1] - s[0]
        length = s[-1] - s[0] + ds0
        s_run = np.concatenate([s - length, s, s + length])
        k_run = np.tile(k, 3)
    else:
        s_run, k_run = s, k
    v_lat = lateral_speed_limit(env, k_run)
    v = v_lat.copy()
    ds = np.diff(s_run)

    def step(v0, kap, d, limit):
        # Heun's step in v^2 over d, the limit evaluated at the a_y of each speed.
        a0 = limit(v0, v0 * v0 * kap)
        v1 = np.sqrt(max(v0 * v0 + 2.0 * a0 * d, 0.0))
        a1 = limit(v1, v1 * v1 * kap)
        return np.sqrt(max(v0 * v0 + (a0 + a1) * d, 0.0))

    if not periodic:
        v[0] = min(v[0], v_start)
    else:
        v[0] = min(v[0], v_lat.min())
    for i in range(len(v) - 1):
        nxt = step(v[i], k_run[i], ds[i], env.drive_limit)
        v[i + 1] = min(v[i + 1], nxt)
    if v_end is not None:
        v[-1] = min(v[-1], v_end)

    for i in range(len(v) - 1, 0, -1):
        prev = step(v[i], k_run[i], ds[i - 1], lambda vb, ay: -env.brake_limit(vb, ay))
        v[i - 1] = min(v[i - 1], prev)
    if periodic:
        v = v[n : 2 * n]
        s_out, k_out = s, k
        v_next = np.append(v[1:], v[0])
        ds_all = np.append(np.diff(s), ds0)
    else:
        s_out, k_out = s, k
        v_next = v[1:]
        ds_all = np.diff(s)
    v_here = v if periodic else v[:-1]
    dt = 2.0 * ds_all / np.maximum(v_here + v_next, 1e-9)
    a_x = (v_next**2 - v_here**2) / (2.0 * ds_all)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    lap_time = float(t[-1])
    if periodic:
        t = t[:-1]
    else:
        a_x = np.append(a_x, a_x[-1])
    return {
        "s": s_out,
        "v": v,
        "a_x": a_x,
        "a_y": v * v * k_out,
        "t": t,
        "lap_time": lap_time,
    }


def qss_lap(name: str, line=None, spacing: float = 1.0, env: Envelope | None = None):
    """QSS standing-start and flying laps of car ``name`` on brondehach's race line.

    Returns:
      dict: ``standing`` (profile over ``line.lap_distance()`` from 0 m/s),
      ``flying`` (periodic profile over the whole line), each a :func:`qss_profile`
      dict.
    """
    if line is None:
        line = raceline.min_curvature(track.load("brondehach"))
    env = envelope(name) if env is None else env
    r = line.resample(spacing)
    s, kappa = np.asarray(r["s"]), np.asarray(r["curvature"])
    lap = line.lap_distance()
    inside = s <= lap
    s_std = np.append(s[inside], lap)
    k_std = np.append(kappa[inside], np.interp(lap, s, kappa))
    return {
        "standing": qss_profile(env, s_std, k_std, v_start=0.0),
        "flying": qss_profile(env, s, kappa, v_start=None),
    }


def qss_telemetry(name: str, line=None, env: Envelope | None = None) -> dict:
    """Car ``name``'s QSS standing-start lap in the telemetry format (float32, [T]).

    Channels ``time, episode_distance, s, speed, vx, vy, ax, ay, lap_time``
    (:func:`a4wd_jax.analysis.save_telemetry` writes it; ``report --qss`` overlays
    it). ``episode_distance`` and ``s`` are the centre-line distances of the race
    line's points (where each lies on the centre line's normals), so the profile
    lines up with a lap's own distance; ``lap_time`` is inf until the last point,
    as an episode's is until it finishes.
    """
    if line is None:
        line = raceline.min_curvature(track.load("brondehach"))
    lap = qss_lap(name, line, env=env)["standing"]
    r = line.resample(1.0)
    centre = np.unwrap(r["centre_s"], period=line.centre_length)
    centre = centre - centre[0]
    s = lap["s"]
    dist = np.interp(
        s, np.append(r["s"], line.length), np.append(centre, line.centre_length)
    )
    n = len(s)
    lap_time = np.full(n, np.inf)
    lap_time[-1] = lap["lap_time"]
    tel = {
        "time": lap["t"],
        "episode_distance": dist,
        "s": np.mod(dist, line.centre_length),
        "speed": lap["v"],
        "vx": lap["v"],
        "vy": np.zeros(n),
        "ax": lap["a_x"],
        "ay": lap["a_y"],
        "lap_time": lap_time,
    }
    return {k: np.asarray(v, np.float32) for k, v in tel.items()}


# -- laps against the envelope ---------------------------------------------------

JERK_QUASI_STEADY = 10.0  # [m/s^3] a sample is quasi-steady below this jerk
YAW_ACCEL_QUASI_STEADY = 1.0  # [rad/s^2]
WHEEL_ACCEL_QUASI_STEADY = 2.0  # [m/s^2] rim acceleration less the body's
SIDESLIP_QUASI_STEADY = 2.0  # [m/s^2] speed times the body slip's rate
# [-] the driveline's release (`driveline_release`) as a share of the sample's own
# acceleration: 1 % moves a sample near the boundary by about 1 % of the envelope, a
# third of `lap_outside_envelope`'s tolerance.
RELEASE_QUASI_STEADY = 0.01
V_MIN_CHECK = 5.0  # [m/s] slower samples are not checked (slip regularisation)


def path_accelerations(telemetry: dict) -> tuple[np.ndarray, np.ndarray]:
    """[m/s^2] (a_t, a_n): the telemetry's car-frame ``ax, ay`` rotated by the body
    slip ``atan2(vy, vx)`` onto the path (along and across the velocity), the
    envelope's axes."""
    ax, ay = np.asarray(telemetry["ax"], float), np.asarray(telemetry["ay"], float)
    vx, vy = np.asarray(telemetry["vx"], float), np.asarray(telemetry["vy"], float)
    b = np.arctan2(vy, vx)
    return ax * np.cos(b) + ay * np.sin(b), -ax * np.sin(b) + ay * np.cos(b)


def _inside(env: Envelope, v, a_t, a_n) -> np.ndarray:
    lat = np.abs(a_n) <= env.lateral_limit(v)
    hi = env.drive_limit(v, a_n)
    lo = env.brake_limit(v, a_n)
    return lat & (a_t <= hi) & (a_t >= lo)


def envelope_scale(env: Envelope, v, a_t, a_n, iterations: int = 40) -> np.ndarray:
    """[-] how far each (a_t, a_n) at speed v lies from the origin relative to the
    envelope's boundary in its direction: <= 1 inside, 1.03 is 3 % outside.

    Bisection on the scale ``lam`` with ``(a_t, a_n) / lam`` on the boundary (the
    diagram at each speed is star-shaped about the origin below the top speed);
    ``nan`` where the origin itself is outside (above the top speed).
    """
    v, a_t, a_n = (np.atleast_1d(np.asarray(x, float)) for x in (v, a_t, a_n))
    lo = np.full(v.shape, 1e-3)
    hi = np.full(v.shape, 1e3)
    for _ in range(iterations):
        mid = np.sqrt(lo * hi)
        ok = _inside(env, v, a_t / mid, a_n / mid)
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    origin = _inside(env, v, np.zeros_like(v), np.zeros_like(v))
    return np.where(origin, hi, np.nan)


def _rate(x, t) -> np.ndarray:
    """d x / d t per sample: the larger of the backward and the forward difference
    (a central difference misses a value that zig-zags from step to step)."""
    x = np.asarray(x, float)
    d = np.diff(x, axis=0) / np.diff(t).reshape((-1,) + (1,) * (x.ndim - 1))
    edge = np.zeros((1,) + x.shape[1:])
    back, fwd = np.concatenate([edge, d]), np.concatenate([d, edge])
    return np.where(np.abs(back) > np.abs(fwd), back, fwd)


def effective_wheel_inertia(params, gear=None) -> np.ndarray:
    """[kg m^2] each wheel's inertia as the simulator's drive hands it to the spin
    step (`a4wd_jax.dynamics`): the wheel's own, and with an engine divided by the
    gear's efficiency plus the gear's inertia reflected through the overall ratio
    and shared by the four wheels (TORCS). ``gear``: [T] 0-based gear index (engine
    cars only); returns [T, 4] with an engine, else (4,)."""
    wheel = np.asarray(params.wheel_inertia, float)
    train = params.powertrain
    if not isinstance(train, pt.EngineDrivetrain):
        return wheel
    if gear is None:
        raise ValueError(
            "an engine car's wheel inertia depends on its gear: none given"
        )
    g = np.asarray(gear, np.int64)
    zero = np.zeros(g.shape, np.float32)
    state = pt.GearboxState(
        gear=g.astype(np.int32), shift_timer=zero, engine_omega=zero
    )
    shared = np.asarray(pt.driveline_inertia(state, train), float)
    efficiency = np.asarray(train.gearbox.efficiency, float)[g]
    return wheel / efficiency[:, None] + shared[:, None]


def spin_inertia(params, telemetry: dict) -> np.ndarray:
    """[T, 4] kg m^2 what ties each wheel's road force to its spin in the simulator's
    linearly implicit spin step (`a4wd_jax.dynamics.wheel_spin`): ``R F_t = T_d - T_b
    - (J + dt R k) d omega / dt``, ``J`` from :func:`effective_wheel_inertia` at the
    logged gear, ``dt`` the physics step and ``k = (F / s) R / sqrt(v_t^2 +
    v_reg^2)`` the tyre's secant stiffness in wheel speed (the envelope's trim
    carries the same term). ``F / s`` is the logged ``hypot(fx, fy)`` over the
    model's regularised slips rebuilt from the logged ``slip_ratio, slip_angle``
    (0 where a tyre is exactly unslipped); ``v_t`` is the body speed along the
    wheel (``cos slip_angle``). Forces and slips are the step's last physics step."""
    omega = np.asarray(telemetry["wheel_omega"], float)
    gear = None
    if "gear" in telemetry:  # as the env logs it, 1 = first gear
        gear = np.rint(np.asarray(telemetry["gear"], float)).astype(np.int64) - 1
    inertia = np.broadcast_to(effective_wheel_inertia(params, gear), omega.shape)
    speed = np.hypot(
        np.asarray(telemetry["vx"], float), np.asarray(telemetry["vy"], float)
    )[:, None]
    alpha = np.asarray(telemetry["slip_angle"], float)
    v_t = speed * np.cos(alpha)
    v_reg2 = float(params.slip_speed) ** 2
    den = np.sqrt(v_t * v_t + v_reg2)
    kappa = np.asarray(telemetry["slip_ratio"], float) * np.maximum(
        np.abs(v_t), dynamics.SLIP_RATIO_EPS
    )
    kappa = kappa / den
    sigma_y = np.sin(alpha) * speed / np.sqrt(speed * speed + v_reg2)
    force = np.hypot(
        np.asarray(telemetry["fx"], float), np.asarray(telemetry["fy"], float)
    )
    slip = np.hypot(kappa, sigma_y)
    per_slip = np.where(slip > 0.0, force / np.where(slip > 0.0, slip, 1.0), 0.0)
    radius = np.asarray(params.wheel_radius, float)
    return inertia + dynamics.DT * radius * radius * per_slip / den


def driveline_release(params, telemetry: dict) -> np.ndarray:
    """[T] m/s^2 the path acceleration the wheels and the driveline hand to the road
    in each telemetry step (the step ending at the sample, as ``ax, ay`` are) by
    spinning slower than the trim's constant slip: ``sum_i J_i (omega_i dv/dt / v -
    d omega_i/dt) / (R_i m)``, ``J_i`` from :func:`spin_inertia` at the sample. The
    envelope's trim accelerates every wheel with the body; a wheel that falls
    behind returns its rotational energy, so its tyre pushes by ``J_i d omega / R_i``
    more than the torque alone would (0 at the first sample)."""
    t = np.asarray(telemetry["time"], float)
    v = np.hypot(np.asarray(telemetry["vx"], float), np.asarray(telemetry["vy"], float))
    omega = np.asarray(telemetry["wheel_omega"], float)
    inertia = spin_inertia(params, telemetry)
    dt = np.diff(t)
    v_mid, omega_mid = 0.5 * (v[1:] + v[:-1]), 0.5 * (omega[1:] + omega[:-1])
    steady = omega_mid * (np.diff(v) / dt / np.maximum(v_mid, 1e-6))[:, None]
    behind = steady - np.diff(omega, axis=0) / dt[:, None]  # [T-1, 4] rad/s^2
    radius = np.asarray(params.wheel_radius, float)
    release = np.sum(inertia[1:] * behind / radius, axis=1) / float(params.mass)
    return np.concatenate([[0.0], release])


def quasi_steady(
    telemetry: dict,
    jerk: float = JERK_QUASI_STEADY,
    yaw_accel: float = YAW_ACCEL_QUASI_STEADY,
    wheel_accel: float = WHEEL_ACCEL_QUASI_STEADY,
    sideslip: float = SIDESLIP_QUASI_STEADY,
    params=None,
    release: float = RELEASE_QUASI_STEADY,
) -> np.ndarray:
    """[T] bool: the samples where the trim's conditions nearly hold.

    At >= :data:`V_MIN_CHECK`, not the first or last sample, with the rates of
    :func:`_rate`:

    * both path accelerations changing by less than ``jerk``;
    * the yaw rate changing by less than ``yaw_accel`` (the trim has ``Mz = 0``);
    * each wheel's rim accelerating with the body, ``|d(omega R)/dt - dv/dt| <
      wheel_accel`` (the trim's slips are constant): a wheel that spins down hands
      its rotational energy to the road, so ``a_t`` can exceed the steady limit by
      ``I |d omega/dt| / (R m)`` for a moment (0.15 g for all four wheels losing a
      slip of 0.04 in one agent step at 50 m/s);
    * the body slip ``beta = atan2(vy, vx)`` nearly constant, ``|v d beta/dt| <
      sideslip``: the trim's path turns with the body (``a_n = v r``); at a spin's
      onset the body yaws faster than the path and ``v d beta/dt`` is the part of
      ``a_n`` that the yaw rate does not explain (13.8 m/s^2 in the sample that
      first failed the check, while its yaw acceleration stayed below 1 rad/s^2);
    * given the car's ``params`` and ``wheel_omega`` in the telemetry, the
      driveline's release (:func:`driveline_release`) below ``release`` of the
      sample's own acceleration ``hypot(a_t, a_n)``. The rim check above takes the
      larger of each rate's two differences on its own, so a wheel that falls
      behind in the step a sample's acceleration belongs to can pass it: the
      passive long run's best lap of 2026-12-24 has two wheels losing 11 and 8
      rad/s^2 on the body in one step at 57.3 m/s, a release of 0.119 m/s^2 that
      put its a_t 3.9 % beyond the envelope (0.4 % without the release).
    """
    t = np.asarray(telemetry["time"], float)
    if t.size < 3:
        return np.zeros(t.shape, bool)
    a_t, a_n = path_accelerations(telemetry)
    speed = np.hypot(
        np.asarray(telemetry["vx"], float), np.asarray(telemetry["vy"], float)
    )
    ok = (np.abs(_rate(a_t, t)) < jerk) & (np.abs(_rate(a_n, t)) < jerk)
    ok &= np.abs(_rate(telemetry["yaw_rate"], t)) < yaw_accel
    beta = np.arctan2(
        np.asarray(telemetry["vy"], float), np.asarray(telemetry["vx"], float)
    )
    ok &= np.abs(speed * _rate(beta, t)) < sideslip
    if "wheel_speed" in telemetry:
        rim = _rate(telemetry["wheel_speed"], t)  # [T, 4] m/s^2
        body = _rate(speed, t)
        ok &= np.max(np.abs(rim - body[:, None]), axis=1) < wheel_accel
    if params is not None and "wheel_omega" in telemetry:
        ok &= np.abs(driveline_release(params, telemetry)) < release * np.hypot(
            a_t, a_n
        )
    ok[[0, -1]] = False
    return ok & (speed >= V_MIN_CHECK)


def lap_outside_envelope(
    env: Envelope,
    telemetry: dict,
    tolerance: float = 0.03,
    near: float = 0.9,
    params=None,
) -> dict:
    """The second validation of an envelope (issue 12): a lap's quasi-steady samples
    (:func:`quasi_steady`, with the driveline's release of the car ``params``:
    only its inertias, gears, wheel radii, slip regularisation and mass are used;
    the default ``cars.make(env.car)`` is the default figures' car, so pass the
    parameters of a car built from other figures) against the car's envelope
    (:func:`envelope_scale`).

    Returns:
      dict: ``checked`` (quasi-steady samples below the top speed), ``outside``
      (those beyond ``1 + tolerance``), ``near_limit`` (those at ``near`` of the
      envelope or beyond: where a lap tests the envelope; a sample far inside it says
      nothing about the limit), ``max_scale`` and its ``speed``.
    """
    params = cars.make(env.car) if params is None else params
    keep = quasi_steady(telemetry, params=params)
    a_t, a_n = path_accelerations(telemetry)
    speed = np.hypot(
        np.asarray(telemetry["vx"], float), np.asarray(telemetry["vy"], float)
    )
    scale = envelope_scale(env, speed[keep], a_t[keep], a_n[keep])
    finite = np.isfinite(scale) & keep[keep]
    if not finite.any():
        none = float("nan")
        return {
            "checked": 0,
            "outside": 0,
            "near_limit": 0,
            "max_scale": none,
            "speed": none,
        }
    worst = int(np.argmax(np.where(finite, scale, -np.inf)))
    return {
        "checked": int(finite.sum()),
        "outside": int(np.sum(scale[finite] > 1.0 + tolerance)),
        "near_limit": int(np.sum(scale[finite] >= near)),
        "max_scale": float(scale[worst]),
        "speed": float(speed[keep][worst]),
    }
