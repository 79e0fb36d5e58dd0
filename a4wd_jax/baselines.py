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

import jax
import jax.numpy as jnp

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
