"""Powertrains: wheel motors (active 4WD), engine, gearbox and differentials (passive).

Sources: TORCS simuv2 1.3.7 ``engine.cpp``, ``transmission.cpp``, ``differential.cpp``
(``shared/design/TORCS_PHYSICS.md`` §6) for the engine torque table, engine braking,
rev limiter, shift time, viscous coupler and limited-slip differential; SPEC §3 for the
conversion of car7-trb1 to 4WD and for the wheel motors.

Simplifications against TORCS (documented in the README):

* the engine is kinematically tied to the mean wheel speed through the gear ratio
  (TORCS's clutch-engaged case); below idle the clutch slips and passes the torque of
  the engine held at idle, so a standing start needs no clutch control;
* the gearbox is automatic: the gear giving the most wheel torque at the current speed,
  with hysteresis; during the shift time no torque is transmitted;
* differential torques are computed from the wheel speeds at the start of the physics
  step (lagged one step, SPEC §3); the limited-slip differentials then limit the speed
  difference of their two wheels by TORCS's own speed pull, a projection that needs no
  stiff locking torque; the axle split is otherwise 50/50 (the spider-gear torque term
  of TORCS's differential is left out).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax.pytree import pytree_dataclass


@pytree_dataclass
class WheelMotors:
    """One motor per wheel (active 4WD): constant torque, then constant power."""

    peak_torque: jax.Array  # [N m] at the wheel, below the base speed, (4,)
    peak_power: jax.Array  # [W] per motor, above the base speed, (4,)


@pytree_dataclass
class Engine:
    """Combustion engine of car7-trb1."""

    omega_table: jax.Array  # [rad/s] engine speeds of the torque table, increasing
    torque_table: jax.Array  # [N m] full-throttle torque at those speeds
    omega_idle: jax.Array  # [rad/s] tickover
    omega_limiter: jax.Array  # [rad/s] rev limiter: no torque above it
    omega_max: jax.Array  # [rad/s] "revs maxi", scales engine braking
    brake_coefficient: jax.Array  # [-] TORCS engine-brake coefficient c_eb


@pytree_dataclass
class Gearbox:
    """Automatic six-speed gearbox with final drive on the central differential."""

    ratios: jax.Array  # [-] forward gear ratios, (n_gears,)
    final_drive: jax.Array  # [-] central differential ratio
    inertia: jax.Array  # [kg m^2] gear inertia on the engine side, (n_gears,)
    efficiency: jax.Array  # [-] gear efficiency: divides the wheel inertia (TORCS)
    shift_time: jax.Array  # [s] torque interruption during a shift
    hysteresis: jax.Array  # [-] relative wheel-torque gain needed to change gear
    downshift_margin: jax.Array  # [-] a target gear must be this far below the limiter


@pytree_dataclass
class Differentials:
    """Central viscous coupler and front/rear limited-slip differentials."""

    central_min_bias: jax.Array  # [-] front torque share when the front spins faster
    central_max_bias: jax.Array  # [-] front share as the rear spins much faster
    central_viscosity: jax.Array  # [s/rad] TORCS viscosity factor nu
    slip_bias: jax.Array  # [-] max speed ratio |w0-w1|/(|w0|+|w1|) at zero torque, (2,)
    locking_torque: jax.Array  # [N m] drive input torque that locks the axle, (2,)
    locking_brake_torque: jax.Array  # [N m] engine-brake input that locks it, (2,)


@pytree_dataclass
class EngineDrivetrain:
    """Passive 4WD: engine, gearbox, central and axle differentials."""

    engine: Engine
    gearbox: Gearbox
    differentials: Differentials


@pytree_dataclass
class MotorState:
    """Wheel motors carry no state of their own."""


@pytree_dataclass
class GearboxState:
    """Passive drivetrain state."""

    gear: jax.Array  # [-] int32 index into Gearbox.ratios (0 = first gear)
    shift_timer: jax.Array  # [s] time left in the current shift (0 = engaged)
    engine_omega: jax.Array  # [rad/s] engine speed


def interp(x: jax.Array, xp: jax.Array, fp: jax.Array) -> jax.Array:
    """``jnp.interp(x, xp, fp)``, the same arithmetic, without a search loop or gather.

    ``jnp.interp``'s binary search and table gathers are separate XLA kernels (a
    loop of them inside every physics step); here the segment is found by comparing
    ``x`` with every point and picked by selects, which fuse with the arithmetic.

    Args:
      x: [...] where to evaluate. xp: [K] increasing points. fp: [K] values there.

    Returns:
      [...] the piecewise-linear interpolation, ``fp[0]`` / ``fp[-1]`` outside.
    """
    K = xp.shape[-1]
    # searchsorted(xp, x, side="right") clipped to [1, K - 1], minus one.
    count = jnp.zeros(x.shape, jnp.int32)
    for k in range(K):
        count = count + (xp[k] <= x).astype(jnp.int32)
    lo = jnp.clip(count, 1, K - 1) - 1
    dx = xp[1:] - xp[:-1]
    df = fp[1:] - fp[:-1]
    x0, f0 = pick(xp[:-1], lo), pick(fp[:-1], lo)
    dx, df = pick(dx, lo), pick(df, lo)
    eps = np.spacing(np.finfo(xp.dtype).eps)
    dx0 = jnp.abs(dx) <= eps
    f = jnp.where(dx0, f0, f0 + ((x - x0) / jnp.where(dx0, 1, dx)) * df)
    f = jnp.where(x < xp[0], fp[0], f)
    return jnp.where(x > xp[-1], fp[-1], f)


def pick(table: jax.Array, index: jax.Array) -> jax.Array:
    """``table[..., index]`` by a chain of selects (exact; fuses, unlike a gather).

    Args:
      table: [..., K] values (leading axes broadcast against ``index``).
      index: [...] int in [0, K); out of range gives ``table[..., 0]``.
    """
    out = jnp.broadcast_to(
        table[..., 0], jnp.broadcast_shapes(index.shape, table.shape[:-1])
    )
    for k in range(1, table.shape[-1]):
        out = jnp.where(index == k, table[..., k], out)
    return out


def motor_torque_limit(omega: jax.Array, motors: WheelMotors) -> jax.Array:
    """Available motor torque at the wheel speed: ``min(T_peak, P_peak / |omega|)``.

    Args:
      omega: [..., 4] rad/s, wheel spin.
      motors: motor parameters.

    Returns:
      [..., 4] N m, the torque a full positive action gives.
    """
    omega_base = motors.peak_power / motors.peak_torque
    return motors.peak_power / jnp.maximum(jnp.abs(omega), omega_base)


def full_throttle_torque(omega_e: jax.Array, engine: Engine) -> jax.Array:
    """Piecewise-linear torque table (TORCS ``SimEngineUpdateTq``)."""
    return interp(omega_e, engine.omega_table, engine.torque_table)


def engine_torque(omega_e: jax.Array, throttle: jax.Array, engine: Engine) -> jax.Array:
    """Engine torque with TORCS's engine braking and rev limiter.

    ``T = T_tab(omega) (a (1 + K) - K)``, ``K = c_eb (omega - idle) / (max - idle)``:
    full table torque at full throttle, engine braking ``-K T_tab`` when closed.

    Args:
      omega_e: rad/s, engine speed.
      throttle: [0, 1].
      engine: engine parameters.

    Returns:
      N m, engine torque (0 above the limiter).
    """
    K = (
        engine.brake_coefficient
        * (omega_e - engine.omega_idle)
        / (engine.omega_max - engine.omega_idle)
    )
    T = full_throttle_torque(omega_e, engine) * (throttle * (1.0 + K) - K)
    return jnp.where(omega_e > engine.omega_limiter, 0.0, T)


def gear_wheel_torques(omega_mean: jax.Array, train: EngineDrivetrain) -> jax.Array:
    """Full-throttle total wheel torque in each gear at a mean wheel speed.

    Args:
      omega_mean: rad/s, mean wheel spin.
      train: drivetrain parameters.

    Returns:
      [n_gears] N m; zero where the engine would be above the limiter.
    """
    G = train.gearbox.ratios * train.gearbox.final_drive
    omega_e = jnp.abs(omega_mean) * G
    T = full_throttle_torque(
        jnp.maximum(omega_e, train.engine.omega_idle), train.engine
    )
    return jnp.where(omega_e > train.engine.omega_limiter, 0.0, T * G)


def shift(
    state: GearboxState, omega_mean: jax.Array, train: EngineDrivetrain, dt: float
) -> GearboxState:
    """Automatic gear choice: the gear with the most wheel torque, with hysteresis.

    A change is made only when no shift is under way and the best gear beats the
    current one by the hysteresis margin (or the current gear is at the limiter). A gear
    other than the current one is a candidate only below ``1 - downshift_margin`` of the
    limiter speed, so that a downshift does not land on the limiter and shift straight
    back. A change starts the shift timer.
    """
    torques = gear_wheel_torques(omega_mean, train)
    G = train.gearbox.ratios * train.gearbox.final_drive
    below = jnp.abs(omega_mean) * G < train.engine.omega_limiter * (
        1.0 - train.gearbox.downshift_margin
    )
    current = jnp.arange(G.shape[0]) == state.gear
    candidates = jnp.where(below | current, torques, -1.0)
    # argmax (the first of equal maxima) as a chain of selects, which fuses.
    best, best_torque = jnp.zeros_like(state.gear), candidates[..., 0]
    for g in range(1, G.shape[-1]):
        better = candidates[..., g] > best_torque
        best = jnp.where(better, g, best)
        best_torque = jnp.where(better, candidates[..., g], best_torque)
    gain_needed = pick(torques, state.gear) * (1.0 + train.gearbox.hysteresis)
    change = (best != state.gear) & (best_torque > gain_needed)
    change = change & (state.shift_timer <= 0.0)
    timer = jnp.where(
        change, train.gearbox.shift_time, jnp.maximum(state.shift_timer - dt, 0.0)
    )
    return state.replace(gear=jnp.where(change, best, state.gear), shift_timer=timer)


def overall_ratio(state: GearboxState, train: EngineDrivetrain) -> jax.Array:
    """Engine speed / mean wheel speed in the current gear."""
    return pick(train.gearbox.ratios, state.gear) * train.gearbox.final_drive


def driveline_inertia(state: GearboxState, train: EngineDrivetrain) -> jax.Array:
    """Gear inertia reflected to each of the four wheels (TORCS: I_gear G^2 shared)."""
    G = overall_ratio(state, train)
    return pick(train.gearbox.inertia, state.gear) * G * G / 4.0


def central_front_share(
    omega_front: jax.Array, omega_rear: jax.Array, diffs: Differentials
) -> jax.Array:
    """Front share of the input torque of TORCS's viscous coupler.

    ``t_min`` while the front spins at least as fast as the rear; rising towards
    ``t_max`` as ``1 - exp(-nu (omega_rear - omega_front))`` when the rear spins faster.
    """
    excess = jnp.maximum(omega_rear - omega_front, 0.0)
    rise = 1.0 - jnp.exp(-diffs.central_viscosity * excess)
    return diffs.central_min_bias + rise * (
        diffs.central_max_bias - diffs.central_min_bias
    )


def lsd_slip_limit(axle_torque: jax.Array, diffs: Differentials) -> jax.Array:
    """Allowed speed ratio of a limited-slip differential at an input torque.

    TORCS: ``s_max = d_slip (1 - D / T_L)`` with ``T_L`` the locking torque (drive) or
    the brake locking torque (engine braking); 0 (locked, a spool) beyond them.

    Args:
      axle_torque: [2] N m, input torque of the front and rear differentials.
      diffs: differential parameters.

    Returns:
      [2] allowed ``|w0 - w1| / (|w0| + |w1|)``.
    """
    lock = jnp.where(
        axle_torque >= 0.0, diffs.locking_torque, diffs.locking_brake_torque
    )
    return diffs.slip_bias * jnp.maximum(1.0 - jnp.abs(axle_torque) / lock, 0.0)


def lsd_speed_pull(wheel_omega: jax.Array, slip_limit: jax.Array) -> jax.Array:
    """Pull the two wheels of each axle together so their speed ratio <= the limit.

    TORCS's limited-slip rule, as a projection: the excess of ``|w0 - w1|`` over
    ``s_max (|w0| + |w1|)`` is removed, half from each wheel, keeping their sum.

    Args:
      wheel_omega: [4] rad/s (FL, FR, RL, RR).
      slip_limit: [2] allowed speed ratio, front and rear.

    Returns:
      [4] rad/s.
    """
    pairs = wheel_omega.reshape(2, 2)
    diff = pairs[:, 0] - pairs[:, 1]
    excess = jnp.maximum(
        jnp.abs(diff) - slip_limit * (jnp.abs(pairs[:, 0]) + jnp.abs(pairs[:, 1])), 0.0
    )
    pull = 0.5 * jnp.sign(diff) * excess
    return jnp.stack([pairs[:, 0] - pull, pairs[:, 1] + pull], axis=1).reshape(4)
