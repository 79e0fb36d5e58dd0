"""Drivers beside the learning agent.

:func:`centre_line_driver` is a scripted driver that uses only the environment's own
outputs (the observation and ``info["telemetry"]``): it follows the centre line with a
Stanley-style steering law and holds a conservative speed target set by the free
distance the forward lidar rays see. It proves the environment is drivable and gives a
first lap time; it is not a fast driver (SPEC §7's classical controller is).

Steering (Stanley, Hoffmann et al. 2007): road-wheel angle
``delta = -angle - atan(k_d d / (v + v_0)) - k_r (r - v kappa_est)`` where ``angle`` is
the car's heading relative to the centre line, ``d`` the lateral offset (both positive
to the left), and the yaw-rate term damps oscillation (``kappa_est`` is left out: the
observation carries no curvature, so the term only damps).

Speed target: ``v_t = min(v_max, sqrt(2 a (D - margin)) + 5 m/s)`` with ``D`` the
longest of the three central lidar rays (0 and +-11.25 deg): the speed from which the
car could brake to rest within the free distance it sees, at a deceleration ``a`` well
below the tyres' limit.
A proportional law on the speed error drives all four wheel torques (active car) or
the pedal (passive and fixed-split car), with braking capped below the level that
locks the front wheels (the cars have no ABS, and a locked front wheel cannot steer).
The driver gives the active car's four wheels the same torque, so its fixed-split
lap is its active lap.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax import cars, envelopes, qss, raceline, tire
from a4wd_jax import powertrain as pt
from a4wd_jax import track as trk
from a4wd_jax.pytree import pytree_dataclass
from a4wd_jax.wrappers import run_episode

_LIDAR_SCALE = 300.0  # the observation's lidar scale (SPEC §1)
_STEER_LOCK = jnp.deg2rad(21.0)


@pytree_dataclass
class DriverGains:
    """Gains of the scripted centre-line driver."""

    k_d: float = 1.2  # [1/s] Stanley cross-track gain (per m of offset, per m/s)
    v_soft: float = 2.0  # [m/s] softening speed of the cross-track term
    k_r: float = 0.05  # [s] yaw-rate damping
    decel: float = 7.0  # [m/s^2] braking assumed by the speed target
    margin: float = 12.0  # [m] free distance kept in reserve
    v_max: float = 60.0  # [m/s] speed cap
    k_v: float = 0.4  # [1/(m/s)] torque or pedal per m/s of speed error
    max_brake: float = 0.3  # [-] brake action limit: 0.3 x 5848 N m stays below the
    # front tyres' grip, so the wheels do not lock (no ABS) and the car still steers


def centre_line_driver(
    obs: jax.Array, telemetry: dict, pedal_car: bool, gains: DriverGains | None = None
) -> jax.Array:
    """One action of the scripted driver.

    Args:
      obs: [28] the env's observation.
      telemetry: the env's ``info["telemetry"]`` (uses ``angle``, ``d``, ``vx``,
        ``yaw_rate``).
      pedal_car: True for the cars driven by one pedal, the passive and the
        fixed-split car (action: steer, pedal); False for the active car (steer and
        the same torque on all four wheels).
      gains: driver gains.

    Returns:
      (2,) or (5,) action in [-1, 1].
    """
    g = DriverGains() if gains is None else gains
    v = telemetry["vx"]
    steer = (
        -telemetry["angle"]
        - jnp.arctan(g.k_d * telemetry["d"] / (jnp.abs(v) + g.v_soft))
        - g.k_r * telemetry["yaw_rate"]
    )
    steer = jnp.clip(steer / _STEER_LOCK, -1.0, 1.0)
    free = jnp.max(obs[7:10]) * _LIDAR_SCALE
    target = jnp.minimum(
        g.v_max, jnp.sqrt(2.0 * g.decel * jnp.maximum(free - g.margin, 0.0)) + 5.0
    )
    pedal = jnp.clip(g.k_v * (target - v), -g.max_brake, 1.0)
    if pedal_car:
        return jnp.stack([steer, pedal])
    return jnp.concatenate([steer[None], jnp.full(4, pedal)])


def drive_episode(
    env, key, gains: DriverGains | None = None, max_steps: int | None = None
):
    """Run the scripted driver for one episode of ``env`` (a single, unwrapped env).

    Returns:
      (telemetry [T, ...], metrics [T], alive [T]) as :func:`wrappers.run_episode`.
    """
    pedal_car = env.action_size == 2  # the passive and the fixed-split car

    def act(state):
        return centre_line_driver(state.obs, state.info["telemetry"], pedal_car, gains)

    return run_episode(env, act, key, max_steps)


# -- the classical controller (SPEC §7, issue 12) -----------------------------------
#
# Path following on the race line, speed tracking of the QSS profile, and for the
# active car a yaw-rate reference with a torque-vectoring allocator; the pedal cars
# get the same path and speed loops with one pedal. Unlike the scripted driver it
# reads the whole state from the telemetry (position, heading, velocities, wheel
# loads, slips, lateral tyre forces): a reference controller, not an agent.

G = 9.80665


@pytree_dataclass
class ClassicalGains:
    """Gains and margins of the classical controller."""

    # Path following (Stanley on the front axle, with curvature feed-forward).
    k_d: float = 1.5  # [1/s] cross-track gain (per m of offset, per m/s)
    v_soft: float = 3.0  # [m/s] softening speed of the cross-track term
    k_psi: float = 1.0  # [-] course-angle error gain
    preview: float = 0.25  # [s] curvature preview (the steering is rate-limited)
    # Speed tracking.
    speed_preview: float = 0.3  # [s] look-ahead of the speed reference
    k_v: float = 1.5  # [1/s] acceleration per m/s of speed error
    # Yaw-rate reference r_ref = v delta / (L + K v^2) and its loop (active car).
    understeer: float = 0.0  # [s^2/m] K: 0 asks for a neutral-steering car
    k_r: float = 6.0  # [1/s] yaw acceleration per rad/s of yaw-rate error
    yaw_cap: float = 1.6  # [g] r_ref is capped at this lateral acceleration / v
    # Friction use and slip limits (ABS and traction control).
    grip_margin: float = 0.95  # [-] share of a wheel's grip the allocator plans on
    k_slip: float = 4.0  # [-] torque cut per unit of relative slip beyond the limit
    slip_margin: float = 0.9  # [-] slip-ratio limit = this x the tyre's peak slip


@pytree_dataclass
class Plan:
    """The race line and the speed profile the controller tracks (JAX arrays).

    ``line`` is the race line as a `Track` (arc length ``s`` from the start normal);
    ``hint_s[i]`` is the line's ``s`` where it crosses the centre line's normal at
    sample ``i`` (``centre_length / N`` apart), the hint of the local projection;
    ``v_ref`` and ``a_ref`` are the QSS profile's speed and acceleration at the
    line's samples.
    """

    line: object  # a4wd_jax.track.Track
    hint_s: jax.Array  # [N] m
    centre_length: jax.Array  # [m]
    v_ref: jax.Array  # [M] m/s
    a_ref: jax.Array  # [M] m/s^2
    peak_slip: jax.Array  # [-] the tyre's peak combined slip


def scaled_envelope(env, lateral: float, drive: float, brake: float):
    """An envelope with its lateral, driving and braking limits scaled (a margin)."""
    return dataclasses.replace(
        env,
        a_y_max=env.a_y_max * lateral,
        a_y=env.a_y * lateral,
        a_x_max=env.a_x_max * drive,
        a_x_min=env.a_x_min * brake,
    )


# The share of each car's envelope the speed profile asks for: the controller
# reacts to errors, so it plans inside the limits it tracks.
PLAN_MARGIN = {"lateral": 0.95, "drive": 1.0, "brake": 0.9}


def make_plan(
    car: str | cars.Car, track, margin: dict | None = None, spacing: float = 1.0
):
    """Car ``car``'s race line on ``track`` and its QSS profile from a standing start
    (the envelope scaled by ``margin``, default `PLAN_MARGIN`).

    Args:
      car: a `cars.Car` (or a car kind of :data:`a4wd_jax.cars.KINDS`, built once
        here). track: a loaded `Track`.
    """
    car = cars.build(car)
    margin = PLAN_MARGIN if margin is None else margin
    line = raceline.min_curvature(track)
    env = scaled_envelope(envelopes.envelope(car), **margin)
    r = line.resample(spacing)
    prof = qss.qss_profile(env, r["s"], r["curvature"], v_start=0.0)
    return Plan(
        line=line.as_track(track, spacing),
        hint_s=jnp.asarray(line.s, jnp.float32),
        centre_length=jnp.asarray(line.centre_length, jnp.float32),
        v_ref=jnp.asarray(np.maximum(prof["v"], 3.0), jnp.float32),
        a_ref=jnp.asarray(prof["a_x"], jnp.float32),
        peak_slip=jnp.asarray(envelopes.peak_slip(car.params), jnp.float32),
    )


def locate_on_line(plan: Plan, telemetry: dict, lever) -> tuple:
    """(s, d, heading) on the race line of the point ``lever`` metres ahead of the CG.

    The search starts at the line's crossing of the normal through the car's
    centre-line ``s`` and covers 24 m either way (`a4wd_jax.track.project`).
    """
    n = plan.hint_s.shape[0]
    i = jnp.floor(telemetry["s"] / (plan.centre_length / n)).astype(jnp.int32) % n
    yaw = telemetry["yaw"]
    x = telemetry["x"] + lever * jnp.cos(yaw)
    y = telemetry["y"] + lever * jnp.sin(yaw)
    return trk.project(plan.line, x, y, plan.hint_s[i], window=24)


def steering_command(plan: Plan, telemetry: dict, params, gains: ClassicalGains):
    """[rad] road-wheel angle: curvature feed-forward plus Stanley feedback.

    ``delta = atan(L kappa(s + v t_p)) - k_psi e_course - atan(k_d d_f / (v + v_0))``
    with ``d_f`` the front axle's offset from the line and ``e_course`` the angle
    between the velocity and the line (the body slip included).
    """
    lf = params.wheel_x[0]
    wheelbase = params.wheel_x[0] - params.wheel_x[2]
    s, d, heading = locate_on_line(plan, telemetry, lf)
    v = jnp.maximum(telemetry["vx"], 0.0)
    kappa = trk.interp(plan.line, plan.line.curvature, s + v * gains.preview)
    course = telemetry["yaw"] + jnp.arctan2(telemetry["vy"], jnp.maximum(v, 1.0))
    e_course = trk.wrap_angle(course - heading)
    return (
        jnp.arctan(wheelbase * kappa)
        - gains.k_psi * e_course
        - jnp.arctan(gains.k_d * d / (v + gains.v_soft))
    ), s


def acceleration_command(plan: Plan, s_line, telemetry: dict, gains: ClassicalGains):
    """[m/s^2] the QSS profile's a_x ahead plus a proportional speed loop."""
    v = telemetry["vx"]
    ahead = s_line + jnp.maximum(v, 0.0) * gains.speed_preview
    v_ref = trk.interp(plan.line, plan.v_ref, ahead)
    a_ref = trk.interp(plan.line, plan.a_ref, ahead)
    return a_ref + gains.k_v * (v_ref - v)


def yaw_rate_reference(delta, v, params, gains: ClassicalGains, a_y_limit):
    """[rad/s] ``v delta / (L + K v^2)``, capped at ``a_y_limit / v``."""
    wheelbase = params.wheel_x[0] - params.wheel_x[2]
    r = v * delta / (wheelbase + gains.understeer * v * v)
    cap = a_y_limit / jnp.maximum(v, 1.0)
    return jnp.clip(r, -cap, cap)


def wheel_grip(telemetry: dict, params, gains: ClassicalGains) -> jax.Array:
    """[N] (4,) the longitudinal force each tyre can add beside its lateral force."""
    fz = jnp.maximum(telemetry["fz"], 0.0)
    peak = tire.friction_coefficient(fz, params.tire) * params.tire.camber_factor * fz
    peak = gains.grip_margin * peak
    fy = telemetry["fy"]
    return jnp.sqrt(jnp.maximum(peak * peak - fy * fy, (0.3 * peak) ** 2))


def allocate(force_x, yaw_moment, fz, grip, params) -> jax.Array:
    """[N] (4,) wheel forces for a total ``force_x`` and a yaw moment ``yaw_moment``.

    The longitudinal force is split in proportion to the normal loads; the yaw moment
    by a left-right difference on each axle, shared by the axles' loads:
    ``Mz = sum_i -y_i F_i``. Each force is then held within its wheel's grip.
    """
    share = fz / jnp.maximum(jnp.sum(fz), 1.0)
    axle_share = jnp.stack([share[0] + share[1], share[2] + share[3]])
    half_track = jnp.stack([params.wheel_y[0], params.wheel_y[2]])
    # Per axle: +dF on the right wheel, -dF on the left; its moment 2 dF half_track.
    d_f = yaw_moment * axle_share / (2.0 * half_track)
    side = jnp.array([-1.0, 1.0, -1.0, 1.0])
    force = force_x * share + side * jnp.repeat(d_f, 2)
    return jnp.clip(force, -grip, grip)


def slip_cut(torque, slip_ratio, limit, gains: ClassicalGains) -> jax.Array:
    """[-] (4,) torque factor of ABS and traction control: 1 below the slip limit,
    falling by ``k_slip`` per unit of relative excess slip in the torque's direction
    (driving: slip > 0; braking: slip < 0), at least 0.2."""
    excess = jnp.maximum(jnp.sign(torque) * slip_ratio - limit, 0.0) / limit
    return jnp.clip(1.0 - gains.k_slip * excess, 0.2, 1.0)


def torque_action(torque, omega, params) -> jax.Array:
    """[-1, 1] (4,) the active car's wheel actions for wheel torques ``torque``."""
    t_drive = pt.motor_torque_limit(omega, params.powertrain)
    act = jnp.where(torque >= 0.0, torque / t_drive, torque / params.brake_torque)
    return jnp.clip(act, -1.0, 1.0)


def full_drive_torque(telemetry: dict, params, passive: bool) -> jax.Array:
    """[N m] (4,) each wheel's drive torque at full pedal now: the motors' limits
    (fixed split), or the passive car's full-throttle torque in its gear shared
    equally (the coupler and differentials move it; the speed loop corrects)."""
    omega = telemetry["wheel_omega"]
    if not passive:
        return pt.motor_torque_limit(omega, params.powertrain)
    gear = jnp.round(telemetry["gear"]).astype(jnp.int32) - 1
    total = pt.pick(pt.gear_wheel_torques(jnp.mean(omega), params.powertrain), gear)
    return jnp.full(4, jnp.maximum(total, 1.0) / 4.0)


def pedal_action(torque, full_drive, params) -> jax.Array:
    """[-1, 1] one pedal for the wheel torques ``torque`` (4,).

    Driving gives ``p full_drive_i`` on every wheel and braking ``-p T_brake,i``: the
    pedal is the smallest wheel's ratio, so no wheel is asked beyond its own grip
    (traction control and ABS on one pedal; braking keeps the brakes' front/rear
    ratio).
    """
    total = jnp.sum(torque)
    drive = jnp.min(jnp.maximum(torque, 0.0) / full_drive)
    brake = jnp.min(jnp.maximum(-torque, 0.0) / params.brake_torque)
    return jnp.clip(jnp.where(total >= 0.0, drive, -brake), -1.0, 1.0)


def classical_action(
    plan: Plan, telemetry: dict, params, car: str, gains: ClassicalGains | None = None
) -> jax.Array:
    """One action of the classical controller for car ``car`` (2 or 5 components).

    1. Steering: `steering_command` on the race line.
    2. Longitudinal force ``m a_cmd + c_d v^2`` (`acceleration_command`).
    3. Active car: yaw moment ``I_z k_r (r_ref - r)`` from `yaw_rate_reference`;
       pedal cars: none (they cannot make one).
    4. `allocate` by normal load within each wheel's grip (`wheel_grip`), then
       `slip_cut` (ABS, traction control) on the measured slip ratios.
    5. Torques to the car's action (`torque_action` or `pedal_action`).
    """
    g = ClassicalGains() if gains is None else gains
    kind = cars.kind(car)
    passive = kind.engine
    delta, s_line = steering_command(plan, telemetry, params, g)
    delta = jnp.clip(delta, -params.steer_lock, params.steer_lock)
    v = jnp.maximum(telemetry["vx"], 0.0)
    a_cmd = acceleration_command(plan, s_line, telemetry, g)
    force_x = params.mass * a_cmd + params.drag_coefficient * v * v
    fz = jnp.maximum(telemetry["fz"], 0.0)
    grip = wheel_grip(telemetry, params, g)
    if kind.per_wheel:  # only a torque per wheel makes a yaw moment
        r_ref = yaw_rate_reference(delta, v, params, g, g.yaw_cap * G)
        yaw_moment = params.yaw_inertia * g.k_r * (r_ref - telemetry["yaw_rate"])
    else:
        yaw_moment = jnp.zeros(())
    force = allocate(force_x, yaw_moment, fz, grip, params)
    torque = force * params.wheel_radius
    limit = g.slip_margin * plan.peak_slip
    torque = torque * slip_cut(torque, telemetry["slip_ratio"], limit, g)
    steer = delta / params.steer_lock
    if kind.per_wheel:
        wheels = torque_action(torque, telemetry["wheel_omega"], params)
        return jnp.concatenate([steer[None], wheels])
    full = full_drive_torque(telemetry, params, passive)
    return jnp.stack([steer, pedal_action(torque, full, params)])


def drive_classical(env, plan: Plan, key, gains: ClassicalGains | None = None):
    """One episode of ``env`` (a single env of car ``env.car``) under the classical
    controller; returns :func:`a4wd_jax.wrappers.run_episode`'s tuple."""

    def act(state):
        return classical_action(
            plan, state.info["telemetry"], env.params, env.car, gains
        )

    return run_episode(env, act, key)
