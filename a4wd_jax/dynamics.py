"""Planar vehicle dynamics at 500 Hz: chassis, load transfer, wheel spin, integration.

:func:`step` advances ONE car by :data:`DT` = 2 ms as a pure, branch-free, jittable
and differentiable function; batch it with ``jax.vmap``, scan it with :func:`rollout`.
Its inputs: :class:`VehicleParams`, :class:`VehicleState` (:func:`init_state`), the
controls and a :class:`Surface`. The model (SPEC §3) has 3 body degrees of freedom
(x, y, yaw) + 4 wheel spins + the steering angle (+ the passive car's gearbox state);
sources: TORCS simuv2 1.3.7 (``shared/design/TORCS_PHYSICS.md`` §1, §3, §4, §7) and,
for the load transfer, Milliken & Milliken, "Race Car Vehicle Dynamics" ch. 18.
Frames and signs (SPEC §4.2): car frame x forward, y left, z up; yaw counter-clockwise
positive; wheels are a trailing axis of 4 in the order FL, FR, RL, RR.

Details (equations, figures, integration, speed, simplifications, checks):
docs/physics.md.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from a4wd_jax import powertrain as pt
from a4wd_jax.pytree import pytree_dataclass
from a4wd_jax.tire import TireParams, fast_atan, fast_cos, fast_sin, force_per_slip

DT = 0.002  # [s] physics step (TORCS RCM_MAX_DT_SIMU)
G = 9.80665  # [m/s^2] TORCS's gravity

# [m/s] below this wheel speed the telemetry slip ratio is divided by it instead
# (SPEC §4.2: (omega R - v) / max(|v|, eps)).
SLIP_RATIO_EPS = 1.0
# [m/s] regularises the direction of rolling resistance at standstill.
_ROLLING_SPEED = 0.5
# [m^2/s^2] below this squared speed the slip angle is reported as 0 (TORCS: 1e-6 m/s).
_ANGLE_EPS2 = 1e-8


@pytree_dataclass
class Surface:
    """What the ground under each wheel offers."""

    friction: jax.Array  # [-] surface friction factor (TORCS "friction"), (4,)
    rolling_resistance: jax.Array  # [-] rolling-resistance coefficient, (4,)


@pytree_dataclass
class VehicleParams:
    """A car: chassis, wheels, aerodynamics, steering, brakes, tyre and powertrain."""

    mass: jax.Array  # [kg] mass moving with the car
    yaw_inertia: jax.Array  # [kg m^2] about the CG
    wheel_x: jax.Array  # [m] wheel centres ahead of the CG, (4,)
    wheel_y: jax.Array  # [m] wheel centres left of the CG, (4,)
    wheel_radius: jax.Array  # [m] loaded rolling radius, (4,)
    wheel_inertia: jax.Array  # [kg m^2] wheel + brake disc + half axle, (4,)
    static_load: jax.Array  # [N] static normal load of each wheel, (4,)
    pitch_lever: jax.Array  # [m] h_lon: longitudinal transfer m ax h_lon / L
    roll_lever: jax.Array  # [m] h_lat: lateral transfer m ay h_lat / track
    roll_share_front: jax.Array  # [-] front axle's share of the roll moment
    drag_coefficient: jax.Array  # [kg/m] body + wing drag, F = c vx |vx|
    downforce: jax.Array  # [N s^2/m^2] per axle (front, rear), F = c vx^2, (2,)
    steer_lock: jax.Array  # [rad] road-wheel angle at full steering action
    steer_rate: jax.Array  # [rad/s] maximum steering speed
    ackermann: jax.Array  # [-] 0 = parallel steering, 1 = TORCS's Ackermann
    brake_torque: jax.Array  # [N m] maximum brake torque per wheel, (4,)
    slip_speed: jax.Array  # [m/s] low-speed regularisation of the slips
    tire: TireParams
    powertrain: pt.WheelMotors | pt.EngineDrivetrain
    road: Surface  # the surface used when ``step`` is given none


@pytree_dataclass
class VehicleState:
    """State of one car (car-frame velocities)."""

    x: jax.Array  # [m] CG position, world frame
    y: jax.Array  # [m]
    yaw: jax.Array  # [rad] heading, counter-clockwise from world x, in [-pi, pi)
    vx: jax.Array  # [m/s] CG velocity, car frame, forward
    vy: jax.Array  # [m/s] CG velocity, car frame, left
    yaw_rate: jax.Array  # [rad/s] counter-clockwise
    wheel_omega: jax.Array  # [rad/s] wheel spin, positive rolling forward, (4,)
    steer: jax.Array  # [rad] road-wheel steering angle (before Ackermann)
    ax: jax.Array  # [m/s^2] specific force of the last step (drives load transfer)
    ay: jax.Array  # [m/s^2]
    powertrain: pt.MotorState | pt.GearboxState


def is_passive(params: VehicleParams) -> bool:
    """True for the engine/gearbox car (a static property of the pytree structure)."""
    return isinstance(params.powertrain, pt.EngineDrivetrain)


def action_size(params: VehicleParams) -> int:
    """5 for the active car (steer + 4 torques), 2 for the passive (steer + pedal)."""
    return 2 if is_passive(params) else 5


def _float(value) -> jax.Array:
    return jnp.asarray(value, dtype=jnp.result_type(float))


def init_state(
    params: VehicleParams,
    x: float = 0.0,
    y: float = 0.0,
    yaw: float = 0.0,
    speed: float = 0.0,
) -> VehicleState:
    """A car at a pose, rolling straight ahead at ``speed`` with free-rolling wheels.

    Args:
      params: the car.
      x, y: [m] CG position. yaw: [rad] heading. speed: [m/s] forward speed.

    Returns:
      The state; the passive car starts in the gear that suits ``speed``.
    """
    speed = _float(speed)
    omega = speed / params.wheel_radius
    if is_passive(params):
        train = params.powertrain
        gear = jnp.argmax(pt.gear_wheel_torques(jnp.mean(omega), train))
        gear = gear.astype(jnp.int32)
        ratio = train.gearbox.ratios[gear] * train.gearbox.final_drive
        drive = pt.GearboxState(
            gear=gear,
            shift_timer=_float(0.0),
            engine_omega=jnp.maximum(jnp.mean(omega) * ratio, train.engine.omega_idle),
        )
    else:
        drive = pt.MotorState()
    zero = _float(0.0)
    return VehicleState(
        x=_float(x),
        y=_float(y),
        yaw=_float(yaw),
        vx=speed,
        vy=zero,
        yaw_rate=zero,
        wheel_omega=omega,
        steer=zero,
        ax=zero,
        ay=zero,
        powertrain=drive,
    )


def wheel_steer_angles(steer: jax.Array, params: VehicleParams) -> jax.Array:
    """Road-wheel angles (4,) from the steering angle, with optional Ackermann.

    The inner front wheel gets ``steer``; the outer one
    ``atan(L tan|d| / (L + T |tan d|))`` with the sign of ``steer`` (TORCS
    ``steer.cpp``); ``ackermann`` blends between that and parallel steering. Rear 0.
    """
    L = jnp.mean(params.wheel_x[:2]) - jnp.mean(params.wheel_x[2:])
    T = params.wheel_y[0] - params.wheel_y[1]
    t = jnp.tan(steer)
    outer = jnp.arctan(L * t / (L + T * jnp.abs(t)))
    outer = steer + params.ackermann * (outer - steer)
    # Turning left (steer > 0) the left wheel is inner: left = max, right = min.
    zero = jnp.zeros_like(steer)
    return jnp.stack([jnp.maximum(steer, outer), jnp.minimum(steer, outer), zero, zero])


def wheel_loads(
    params: VehicleParams, vx: jax.Array, ax: jax.Array, ay: jax.Array
) -> jax.Array:
    """Quasi-static normal loads (4,) in N: static + downforce + load transfer.

    Longitudinal transfer ``m ax h_lon / L`` moves load from the front axle to the
    rear under acceleration; lateral transfer per axle ``share m ay h_lat / track``
    moves load to the outside (right wheels in a left turn, ``ay > 0``). Never below 0.
    """
    m = params.mass
    L = jnp.mean(params.wheel_x[:2]) - jnp.mean(params.wheel_x[2:])
    track = params.wheel_y[0::2] - params.wheel_y[1::2]  # front, rear
    aero = params.downforce * vx * vx / 2.0  # per wheel of each axle
    lon = m * ax * params.pitch_lever / L / 2.0  # per wheel
    share = jnp.stack([params.roll_share_front, 1.0 - params.roll_share_front])
    lat = share * m * ay * params.roll_lever / track  # per wheel of each axle
    F_z = params.static_load + jnp.stack(
        [
            aero[0] - lon - lat[0],
            aero[0] - lon + lat[0],
            aero[1] + lon - lat[1],
            aero[1] + lon + lat[1],
        ]
    )
    return jnp.maximum(F_z, 0.0)


def _slip_angle(v_t: jax.Array, v_n: jax.Array) -> jax.Array:
    # Double where: atan2's gradient is NaN at (0, 0) even where the value is masked.
    moving = v_t * v_t + v_n * v_n > _ANGLE_EPS2
    safe_t = jnp.where(moving, v_t, 1.0)
    return jnp.where(moving, jnp.arctan2(jnp.where(moving, v_n, 0.0), safe_t), 0.0)


def _motor_drive(
    params: VehicleParams, state: VehicleState, controls: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, pt.MotorState, dict, jax.Array]:
    """Active car: per-wheel motor torque (action > 0) or brake torque (< 0)."""
    torque = controls[1:5]
    drive = jnp.maximum(torque, 0.0) * pt.motor_torque_limit(
        state.wheel_omega, params.powertrain
    )
    brake = jnp.maximum(-torque, 0.0) * params.brake_torque
    return drive, brake, params.wheel_inertia, state.powertrain, {}, jnp.zeros(2)


def _engine_drive(
    params: VehicleParams, state: VehicleState, controls: jax.Array, dt: float
) -> tuple[jax.Array, jax.Array, jax.Array, pt.GearboxState, dict, jax.Array]:
    """Passive car: gear choice, engine torque, coupler and differential split."""
    train = params.powertrain
    pedal = controls[1]
    omega = state.wheel_omega
    omega_mean = _sum4(omega) / 4.0
    gbox = pt.shift(state.powertrain, omega_mean, train, dt)
    ratio = pt.overall_ratio(gbox, train)
    omega_e = jnp.maximum(omega_mean * ratio, train.engine.omega_idle)
    T_e = pt.engine_torque(omega_e, jnp.maximum(pedal, 0.0), train.engine)
    D = jnp.where(gbox.shift_timer > 0.0, 0.0, T_e * ratio)
    front = pt.central_front_share(
        (omega[0] + omega[1]) / 2.0, (omega[2] + omega[3]) / 2.0, train.differentials
    )
    axle = jnp.stack([D * front, D * (1.0 - front)])
    drive = jnp.repeat(axle / 2.0, 2)
    brake = jnp.maximum(-pedal, 0.0) * params.brake_torque
    inertia = params.wheel_inertia / pt.pick(train.gearbox.efficiency, gbox.gear)
    inertia = inertia + pt.driveline_inertia(gbox, train)
    gbox = gbox.replace(engine_omega=omega_e)
    info = {
        "gear": (gbox.gear + 1).astype(omega.dtype),
        "engine_rpm": omega_e * (30.0 / jnp.pi),
    }
    slip_limit = pt.lsd_slip_limit(axle, train.differentials)
    return drive, brake, inertia, gbox, info, slip_limit


def _drive(
    params: VehicleParams, state: VehicleState, controls: jax.Array, dt: float
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, dict, jax.Array]:
    """Drive torque, brake torque, wheel inertia, drivetrain state and info (4,)."""
    if is_passive(params):
        return _engine_drive(params, state, controls, dt)
    return _motor_drive(params, state, controls)


def steering(params: VehicleParams, steer: jax.Array, command: jax.Array, dt: float):
    """The road-wheel steering angle after a step, rate-limited towards the command.

    Args:
      params: the car. steer: [rad] the angle before the step.
      command: [-1, 1] the steering action (+1 full left). dt: [s] step length.

    Returns:
      [rad] ``steer + clip(command steer_lock - steer, +-steer_rate dt)`` (TORCS
      ``steer.cpp``).
    """
    max_move = params.steer_rate * dt
    return steer + jnp.clip(command * params.steer_lock - steer, -max_move, max_move)


def wheel_steer_trig(
    steer: jax.Array, params: VehicleParams
) -> tuple[jax.Array, jax.Array]:
    """``cos`` and ``sin`` (4,) of :func:`wheel_steer_angles`, from five per car.

    The same angles: the inner front wheel at ``steer``, the outer at
    ``steer + a (atan(L t / (L + T |t|)) - steer)`` with ``t = tan(steer) = sin / cos``,
    the rear ones at 0 (cos 1, sin 0); which front wheel is the inner one is decided
    as there, by max / min of the two angles. ``|steer| <= 5 pi / 4`` (the fast
    sine and cosine; a steering lock is below pi / 2).
    """
    L = jnp.mean(params.wheel_x[:2]) - jnp.mean(params.wheel_x[2:])
    T = params.wheel_y[0] - params.wheel_y[1]
    cos_s, sin_s = fast_cos(steer), fast_sin(steer)
    t = sin_s / cos_s
    outer = fast_atan(L * t / (L + T * jnp.abs(t)))
    outer = steer + params.ackermann * (outer - steer)
    cos_o, sin_o = fast_cos(outer), fast_sin(outer)
    # Turning left (steer > 0) the left wheel is inner: left = max, right = min.
    left_inner = steer >= outer
    one, zero = jnp.ones_like(steer), jnp.zeros_like(steer)
    cos_d = jnp.stack(
        [jnp.where(left_inner, cos_s, cos_o), jnp.where(left_inner, cos_o, cos_s)]
    )
    sin_d = jnp.stack(
        [jnp.where(left_inner, sin_s, sin_o), jnp.where(left_inner, sin_o, sin_s)]
    )
    return (
        jnp.concatenate([cos_d, jnp.stack([one, one])]),
        jnp.concatenate([sin_d, jnp.stack([zero, zero])]),
    )


def _sum4(v: jax.Array) -> jax.Array:
    # Over the wheel axis as three adds: XLA's CPU reduction of a minor axis of 4
    # is a library call per reduction.
    return (v[..., 0] + v[..., 1]) + (v[..., 2] + v[..., 3])


def wheel_velocities(
    params: VehicleParams, vx, vy, r, cos_d: jax.Array, sin_d: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Hub velocities (4,) along (``v_t``) and across (``v_n``) each wheel's heading.

    Args:
      params: the car. vx, vy: [m/s] CG velocity, car frame. r: [rad/s] yaw rate.
      cos_d, sin_d: (4,) of the road-wheel angles.
    """
    u = vx - r * params.wheel_y
    w = vy + r * params.wheel_x
    return u * cos_d + w * sin_d, -u * sin_d + w * cos_d


def wheel_slips(
    params: VehicleParams, v_t: jax.Array, v_n: jax.Array, omega: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Regularised slips (4,): ``kappa``, ``sigma_y`` and ``1 / sqrt(v_t^2 + v_reg^2)``.

    ``kappa = (omega R - v_t) / sqrt(v_t^2 + v_reg^2)``, ``sigma_y = v_n /
    sqrt(v_t^2 + v_n^2 + v_reg^2)``: finite at standstill and sliding sideways.
    """
    v_reg2 = params.slip_speed * params.slip_speed
    inv_den = jax.lax.rsqrt(v_t * v_t + v_reg2)
    sigma_y = v_n * jax.lax.rsqrt(v_t * v_t + v_n * v_n + v_reg2)
    kappa = (omega * params.wheel_radius - v_t) * inv_den
    return kappa, sigma_y, inv_den


def wheel_spin(
    params: VehicleParams,
    omega: jax.Array,
    torques: tuple[jax.Array, jax.Array, jax.Array],
    tyre: tuple[jax.Array, jax.Array, jax.Array],
    dt: float,
) -> jax.Array:
    """Wheel spin (4,) after the step: linearly implicit, with a Coulomb brake.

    ``(I + dt R k) w' = I w + dt (T_d - R F_t(w) + R k w) - dt T_b sign(w')``,
    solved exactly by a soft threshold. ``k`` is the tyre's secant stiffness in the
    wheel speed, ``(F / s) R / v``: positive, at least the tangent stiffness where the
    tyre curve rises, and costing nothing extra. Any ``k > 0`` leaves the equilibria
    exact (``T_d - T_b = R F_t``), so it only sets how the spin transient is damped.

    Args:
      params: the car. omega: (4,) rad/s before the step.
      torques: (drive, brake, inertia), (4,) each: N m, N m, kg m^2.
      tyre: (per_slip, F_t, inv_den), (4,) each: the tyre's ``F / s`` (N), its
        longitudinal force (N) and ``1 / sqrt(v_t^2 + v_reg^2)`` (s/m).
      dt: [s] step length.
    """
    drive, brake, inertia = torques
    per_slip, F_t, inv_den = tyre
    R = params.wheel_radius
    k = per_slip * R * inv_den
    lhs = inertia + dt * R * k
    z = inertia * omega + dt * (drive - R * F_t + R * k * omega)
    return jnp.sign(z) * jnp.maximum(jnp.abs(z) - dt * brake, 0.0) / lhs


def body_forces(
    params: VehicleParams,
    surface: Surface,
    vx,
    vy,
    F_z: jax.Array,
    wheel_forces: tuple[jax.Array, jax.Array, jax.Array, jax.Array],
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Force (N) and yaw moment (N m) on the body, car frame: tyres, aero, rolling.

    Args:
      params: the car. surface: the ground. vx, vy: [m/s] CG velocity.
      F_z: (4,) N normal loads. wheel_forces: (F_t, F_n, cos_d, sin_d), (4,) each:
        the tyre forces in each wheel's frame and its steering angle's cos, sin.

    Returns:
      (Fx, Fy, Mz).
    """
    F_t, F_n, cos_d, sin_d = wheel_forces
    fx_w = F_t * cos_d - F_n * sin_d
    fy_w = F_t * sin_d + F_n * cos_d
    rolling = _sum4(F_z * surface.rolling_resistance)
    rolling = rolling * jax.lax.rsqrt(vx * vx + vy * vy + _ROLLING_SPEED**2)
    Fx = _sum4(fx_w) - params.drag_coefficient * vx * jnp.abs(vx) - rolling * vx
    Fy = _sum4(fy_w) - rolling * vy
    Mz = _sum4(params.wheel_x * fy_w - params.wheel_y * fx_w)
    return Fx, Fy, Mz


def integrate_body(
    params: VehicleParams, state: VehicleState, ax, ay, Mz, dt: float
) -> dict[str, jax.Array]:
    """Semi-implicit Euler of the body (TORCS ``car.cpp``), velocity rotated exactly.

    World velocity after the step = Rot(yaw) (v + a dt); car-frame velocity after it
    = Rot(-r' dt) (v + a dt); the position moves with the world velocity.

    Returns:
      ``x, y, yaw`` (wrapped to [-pi, pi)), ``vx, vy, yaw_rate`` after the step.
    """
    vx, vy, r = state.vx, state.vy, state.yaw_rate
    r_new = r + dt * Mz / params.yaw_inertia
    vx1 = vx + dt * ax
    vy1 = vy + dt * ay
    # The fast sine and cosine hold for |angle| <= 5 pi / 4: a yaw handed in outside
    # [-pi, pi) is wrapped first (the step keeps it inside).
    yaw0 = state.yaw
    yaw0 = jnp.where(
        jnp.abs(yaw0) > jnp.pi, yaw0 - 2 * jnp.pi * jnp.round(yaw0 / (2 * jnp.pi)), yaw0
    )
    cos_y, sin_y = fast_cos(yaw0), fast_sin(yaw0)
    turn = r_new * dt
    # |turn| < 0.02 rad for any yaw rate a car reaches: the 4th-order series is exact
    # in float32 and saves two transcendentals per step.
    turn2 = turn * turn
    cos_t = 1.0 - turn2 * (0.5 - turn2 / 24.0)
    sin_t = turn * (1.0 - turn2 / 6.0)
    yaw = state.yaw + turn
    yaw = jnp.where(yaw >= jnp.pi, yaw - 2 * jnp.pi, yaw)
    yaw = jnp.where(yaw < -jnp.pi, yaw + 2 * jnp.pi, yaw)
    return {
        "x": state.x + dt * (vx1 * cos_y - vy1 * sin_y),
        "y": state.y + dt * (vx1 * sin_y + vy1 * cos_y),
        "yaw": yaw,
        "vx": vx1 * cos_t + vy1 * sin_t,
        "vy": -vx1 * sin_t + vy1 * cos_t,
        "yaw_rate": r_new,
    }


def step(
    params: VehicleParams,
    state: VehicleState,
    controls: jax.Array,
    surface: Surface | None = None,
    dt: float = DT,
) -> tuple[VehicleState, dict[str, jax.Array]]:
    """Advance one car by one physics step.

    Args:
      params: the car (:func:`a4wd_jax.cars.active_4wd` or ``passive_4wd``).
      state: its state.
      controls: the action, clipped to [-1, 1] here again: (5,) steer (+1 full left),
        then torque FL, FR, RL, RR (+1 full motor torque, -1 full brake) for the
        active car; (2,) steer, pedal (+1 full throttle, -1 full brake) for the passive.
      surface: the ground under each wheel; ``params.road`` if None.
      dt: [s] step length.

    Returns:
      (new state, info): info holds this step's ``vx, vy, speed, yaw_rate, ax, ay,
      steer`` (road-wheel angle, rad) and per wheel (4,) ``wheel_omega, wheel_speed,
      drive_torque, brake_torque`` (the brake torque commanded, N m), ``fz, fx, fy``
      (wheel frame, N), ``slip_ratio, slip_angle``; the passive car adds ``gear``
      (1-6) and ``engine_rpm``. Velocities are the new state's, forces and
      accelerations those that acted during the step.
    """
    surface = params.road if surface is None else surface
    controls = jnp.clip(controls, -1.0, 1.0)
    R = params.wheel_radius
    omega = state.wheel_omega

    steer = steering(params, state.steer, controls[0], dt)
    cos_d, sin_d = wheel_steer_trig(steer, params)
    v_t, v_n = wheel_velocities(
        params, state.vx, state.vy, state.yaw_rate, cos_d, sin_d
    )
    F_z = wheel_loads(params, state.vx, state.ax, state.ay)
    kappa, sigma_y, inv_den = wheel_slips(params, v_t, v_n, omega)
    per_slip = force_per_slip(kappa, sigma_y, F_z, surface.friction, params.tire)
    F_t = per_slip * kappa
    F_n = -per_slip * sigma_y

    drive, brake, inertia, drive_state, drive_info, slip_limit = _drive(
        params, state, controls, dt
    )
    omega_new = wheel_spin(
        params, omega, (drive, brake, inertia), (per_slip, F_t, inv_den), dt
    )
    if is_passive(params):
        omega_new = pt.lsd_speed_pull(omega_new, slip_limit)

    Fx, Fy, Mz = body_forces(
        params, surface, state.vx, state.vy, F_z, (F_t, F_n, cos_d, sin_d)
    )
    ax = Fx / params.mass
    ay = Fy / params.mass
    body = integrate_body(params, state, ax, ay, Mz, dt)
    new = VehicleState(
        **body,
        wheel_omega=omega_new,
        steer=steer,
        ax=ax,
        ay=ay,
        powertrain=drive_state,
    )
    info = {
        "vx": new.vx,
        "vy": new.vy,
        "speed": jnp.sqrt(new.vx * new.vx + new.vy * new.vy),
        "yaw_rate": new.yaw_rate,
        "ax": ax,
        "ay": ay,
        "steer": steer,
        "wheel_omega": omega_new,
        "wheel_speed": omega_new * R,
        "drive_torque": drive,
        "brake_torque": brake,
        "fz": F_z,
        "fx": F_t,
        "fy": F_n,
        "slip_ratio": (omega * R - v_t) / jnp.maximum(jnp.abs(v_t), SLIP_RATIO_EPS),
        "slip_angle": _slip_angle(v_t, v_n),
        **drive_info,
    }
    return new, info


def rollout(
    params: VehicleParams,
    state: VehicleState,
    controls: jax.Array,
    surface: Surface | None = None,
    dt: float = DT,
) -> tuple[VehicleState, dict[str, jax.Array]]:
    """Run :func:`step` over a sequence of controls with ``lax.scan``.

    Args:
      params: the car. state: the start.
      controls: [T, action_size] one control per physics step.
      surface: the ground (fixed for the rollout); ``params.road`` if None.
      dt: [s] step length.

    Returns:
      (final state, info stacked over time: each entry [T, ...]).
    """

    def body(s, c):
        return step(params, s, c, surface, dt)

    return jax.lax.scan(body, state, controls)
