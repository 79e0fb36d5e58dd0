"""Racing environment: observation, reward (paper Eq. 1-3), terminations, brax `Env`.

One environment (one car on one track): `make_env` builds a `RacingEnv` (a brax
``Env`` and a pytree) from an `EnvConfig`; `reset` and `step` are the pure functions
behind it. Batch it with ``jax.vmap`` or the wrappers of :mod:`a4wd_jax.wrappers`.
One agent step (0.05 s) is a ``lax.scan`` of ``substeps`` = 25 physics steps of
:data:`a4wd_jax.dynamics.DT` = 2 ms with the action held, then one Frenet projection of
the CG, one lidar scan, the observation, the reward and the terminations. Sources:
Bári & Palkovics (2025), Table "Observation vector elements", Eq. 1-3 and Table
"Parameters for the reward function"; SPEC §1 and §4 (frames and signs: §4.2).

Details (observation, action, reward, terminations, the readings of the paper's
ambiguities, frames, telemetry, brax's trainer): docs/environment.md.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from a4wd_jax import cars, dynamics, lidar
from a4wd_jax import track as trk
from a4wd_jax.pytree import pytree_dataclass

OBSERVATION_SIZE = 28
# Observation scales (divide by), paper Table "Observation vector elements".
LIDAR_SCALE = 300.0  # [m]
WHEEL_SPEED_SCALE = 80.0  # [m/s]
ANGLE_SCALE = math.pi  # [rad]
VELOCITY_SCALE = 300.0  # [m/s]
YAW_RATE_SCALE = math.pi  # [rad/s]
ACCEL_SCALE = 100.0  # [m/s^2]

TERMINATIONS = (
    "finish",
    "damage",
    "off_track",
    "turned_back",
    "backwards",
    "low_progress",
)  # in priority order
METRICS = (
    "reward_progress",
    "reward_termination",
    "reward_action",
    *(f"term_{name}" for name in TERMINATIONS),
    "term_non_finite",
    "nonfinite_actions",
)
_STARTS = ("standing", "random")
_DISTANCE_SCALES = ("track_length", "none")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Everything about the environment but the car's parameters and the track.

    Hashable (static under ``jit``). ``car`` names the car kind
    (:data:`a4wd_jax.cars.KINDS`): the action the env takes and how it drives the
    car's parameters (the fixed-split car's (steer, pedal) becomes the active car's
    five controls, :func:`a4wd_jax.cars.controls`).
    """

    car: str = "active"  # "active" | "passive" | "fixed_split"
    finish_distance: float = 3900.0  # [m] episode distance of the finish (paper)
    time_limit: float = 150.0  # [s] truncation (not termination); inf = none
    p_sc: float = 15.0  # [-] Eq. 2 action scale
    p_bnd: float = 1.2  # [-] Eq. 2 action bound
    v_ref: float = 20.0  # [m/s] the paper's reference speed; Eq. 1-3 do not use it
    action_cap: float = 1e3  # [-] |a| is capped here inside Eq. 2 (float32 overflow)
    reward_finish: float = 100.0  # [-] r_ter for reaching the finish
    reward_damage: float = -10.0  # [-] r_ter for touching a barrier
    reward_off_track: float = -10.0  # [-] r_ter for |track_pos| > off_track
    reward_turned_back: float = -10.0  # [-] r_ter for cos(angle) < 0
    reward_backwards: float = -10.0  # [-] r_ter for ds/dt < backwards_speed
    reward_low_progress: float = -10.0  # [-] r_ter for low progress
    reward_non_finite: float = 0.0  # [-] r_ter for a non-finite physics state (ours)
    off_track: float = 1.2  # [-] |track_pos| beyond which the car is off track
    low_progress_steps: int = 500  # [-] agent steps after which low progress counts
    backwards_speed: float = -0.1  # [m/s] ds/dt below this is progress backwards
    substeps: int = 25  # [-] physics steps per agent step (0.05 s at 2 ms)
    start: str = "standing"  # "standing" (start line, centre, at rest) or "random"
    obs_distance_scale: str = "track_length"  # or "none" (raw metres)
    skid_factor: float = 0.0  # [-] tyre skid factor (0 TORCS "pro", 0.3 "semi-pro")
    body_length: float = 4.39  # [m] car body, centred on the CG (damage test)
    body_width: float = 1.94  # [m]
    random_offset: float = 0.25  # [-] random start: max |d| as a share of half width
    random_heading: float = 0.1  # [rad] random start: max heading error
    random_lateral_accel: float = 8.0  # [m/s^2] random start: v^2 kappa below this
    random_max_speed: float = 40.0  # [m/s] random start: speed cap
    random_lookahead: float = 80.0  # [m] random start: curvature looked at ahead

    def __post_init__(self):
        def number(name, positive=True, allow_inf=False, integer=False):
            value = getattr(self, name)
            kind = int if integer else (int, float)
            if isinstance(value, bool) or not isinstance(value, kind):
                want = "an integer" if integer else "a number"
                raise ValueError(f"{name} must be {want}, got {value!r}")
            if math.isnan(value) or (math.isinf(value) and not allow_inf):
                raise ValueError(f"{name} must be finite, got {value!r}")
            if positive and not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")

        for name in ("finish_distance", "p_sc", "action_cap", "off_track"):
            number(name)
        number("time_limit", allow_inf=True)
        number("substeps", integer=True)
        number("low_progress_steps", positive=False, integer=True)
        if self.low_progress_steps < 0:
            raise ValueError(
                f"low_progress_steps must be >= 0: {self.low_progress_steps}"
            )
        for name in ("p_bnd", "v_ref", "backwards_speed", "skid_factor"):
            number(name, positive=False)
        for name in (f"reward_{t}" for t in (*TERMINATIONS, "non_finite")):
            number(name, positive=False)
        for name in ("body_length", "body_width", "random_lateral_accel"):
            number(name)
        for name in ("random_max_speed", "random_lookahead"):
            number(name)
        for name in ("random_offset", "random_heading"):
            number(name, positive=False)
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        cars.kind(self.car)  # ValueError naming the valid kinds
        if self.start not in _STARTS:
            raise ValueError(f"start must be one of {_STARTS}, got {self.start!r}")
        if self.obs_distance_scale not in _DISTANCE_SCALES:
            raise ValueError(
                f"obs_distance_scale must be one of {_DISTANCE_SCALES}, "
                f"got {self.obs_distance_scale!r}"
            )

    @property
    def dt(self) -> float:
        """[s] agent step."""
        return self.substeps * dynamics.DT

    @property
    def limit_steps(self) -> float:
        """Agent steps at which the episode is truncated (inf for no limit)."""
        if math.isinf(self.time_limit):
            return math.inf
        return math.ceil(self.time_limit / self.dt - 1e-9)


@pytree_dataclass
class EnvState:
    """Everything that restarts with an episode (brax's ``pipeline_state``)."""

    car: dynamics.VehicleState
    s: jax.Array  # [m] CG's arc length at the end of the last agent step, [0, length)
    d: jax.Array  # [m] CG's lateral offset, + left
    angle: jax.Array  # [rad] car x axis to centre-line direction, CCW +
    start_s: jax.Array  # [m] arc length at the episode's start
    distance: jax.Array  # [m] episode distance: sum of Eq. 1's progress
    steps: jax.Array  # [-] int32 agent steps taken in this episode
    episode_reward: jax.Array  # [-] sum of Eq. 3 so far
    lap_time: jax.Array  # [s] time at which distance crossed finish_distance; NaN


def _f32(x) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


def action_penalty(action: jax.Array, config: EnvConfig) -> jax.Array:
    """Eq. 2: ``sum_i (|a_i| / p_sc - p_bnd + 1)^2`` on the raw action.

    Args:
      action: [A] the action received (non-finite entries already replaced by 0).
      config: p_sc, p_bnd and the cap of |a|.

    Returns:
      [-] scalar penalty (>= 0; 0 where every |a_i| = p_sc (p_bnd - 1) = 3).
    """
    a = jnp.minimum(jnp.abs(action), config.action_cap)
    return jnp.sum((a / config.p_sc - config.p_bnd + 1.0) ** 2)


def wrap_progress(ds: jax.Array, length: jax.Array) -> jax.Array:
    """Eq. 1 across the start/finish line: ``ds`` wrapped into [-length/2, length/2)."""
    return jnp.mod(ds + 0.5 * length, length) - 0.5 * length


def track_speed(track: trk.Track, s, d, angle, vx, vy) -> jax.Array:
    """Speed along the track ``ds/dt = (vx cos(angle) - vy sin(angle)) / (1 - k d)``.

    Args:
      track: the track. s, d: [m] CG's Frenet coordinates. angle: [rad] car to track.
      vx, vy: [m/s] CG velocity in the car frame.

    Returns:
      [m/s] rate of change of the arc length (1 - k d floored at 0.05).
    """
    kappa = trk.interp(track, track.curvature, s)
    along = vx * jnp.cos(angle) - vy * jnp.sin(angle)
    return along / jnp.maximum(1.0 - kappa * d, 0.05)


def wheel_surface(
    params: dynamics.VehicleParams, track: trk.Track, s, d, angle
) -> dynamics.Surface:
    """The ground under each wheel: road, border or side zone of its side.

    A wheel's lateral offset is ``d + x_w sin(angle) + y_w cos(angle)``; the widths
    are taken at the CG's arc length ``s``.

    Returns:
      Surface with friction and rolling resistance, (4,) each.
    """
    lat = d + params.wheel_x * jnp.sin(angle) + params.wheel_y * jnp.cos(angle)
    at = lambda values: trk.interp(track, values, s)  # noqa: E731
    left = lat >= 0.0
    off = jnp.abs(lat)
    road = jnp.where(left, at(track.width_left), at(track.width_right))
    border = road + jnp.where(left, at(track.border_left), at(track.border_right))

    def pick(on_road, left_border, right_border, left_side, right_side):
        on_border = jnp.where(left, at(left_border), at(right_border))
        on_side = jnp.where(left, at(left_side), at(right_side))
        return jnp.where(
            off <= road, at(on_road), jnp.where(off <= border, on_border, on_side)
        )

    friction = pick(
        track.friction_road,
        track.friction_border_left,
        track.friction_border_right,
        track.friction_side_left,
        track.friction_side_right,
    )
    rolling = pick(
        track.rolling_road,
        track.rolling_border_left,
        track.rolling_border_right,
        track.rolling_side_left,
        track.rolling_side_right,
    )
    return dynamics.Surface(friction=friction, rolling_resistance=rolling)


def body_touches_barrier(track: trk.Track, s, d, angle, config: EnvConfig) -> jax.Array:
    """Damage test: any body corner beyond a barrier face (at the CG's arc length)."""
    cx = 0.5 * config.body_length * jnp.array([1.0, 1.0, -1.0, -1.0])
    cy = 0.5 * config.body_width * jnp.array([1.0, -1.0, 1.0, -1.0])
    lat = d + cx * jnp.sin(angle) + cy * jnp.cos(angle)
    left = trk.interp(track, track.barrier_left, s)
    right = trk.interp(track, track.barrier_right, s)
    return jnp.any((lat > left) | (lat < -right))


def _zero_physics_info(params, car) -> dict[str, jax.Array]:
    """A physics-info dict of the right structure for a car at rest (reset)."""
    shapes = jax.eval_shape(
        lambda: dynamics.step(
            params, car, jnp.zeros(dynamics.action_size(params)), None
        )[1]
    )
    info = {k: jnp.zeros(v.shape, v.dtype) for k, v in shapes.items()}
    radius = params.wheel_radius
    info.update(
        vx=car.vx,
        vy=car.vy,
        speed=jnp.sqrt(car.vx**2 + car.vy**2),
        yaw_rate=car.yaw_rate,
        steer=car.steer,
        wheel_omega=car.wheel_omega,
        wheel_speed=car.wheel_omega * radius,
        fz=params.static_load,
    )
    if dynamics.is_passive(params):
        info["gear"] = (car.powertrain.gear + 1).astype(jnp.float32)
        info["engine_rpm"] = car.powertrain.engine_omega * (30.0 / jnp.pi)
    return info


def _frenet(track, car, s_hint):
    s, d, heading = trk.project(track, car.x, car.y, s_hint)
    angle = trk.wrap_angle(car.yaw - heading)
    return s, d, angle


def observe(
    track: trk.Track,
    params: dynamics.VehicleParams,
    ps: EnvState,
    angle: jax.Array,
    ax: jax.Array,
    ay: jax.Array,
    config: EnvConfig,
) -> jax.Array:
    """The paper's 28 observations, scaled (SPEC §1 table).

    Returns:
      [28] float32: 0-16 lidar / 300 m; 17-20 wheel speeds FL, FR, RL, RR / 80 m/s;
      21 episode distance / track length (or m); 22 angle / pi; 23 vx / 300 m/s;
      24 vy / 300 m/s; 25 yaw rate / pi; 26 ax / 100 m/s^2; 27 ay / 100 m/s^2.
    """
    car = ps.car
    rays = lidar.scan(track, car.x, car.y, car.yaw, ps.s)
    wheel_speed = car.wheel_omega * params.wheel_radius
    scale = track.length if config.obs_distance_scale == "track_length" else 1.0
    obs = jnp.concatenate(
        [
            rays / LIDAR_SCALE,
            wheel_speed / WHEEL_SPEED_SCALE,
            jnp.stack(
                [
                    ps.distance / scale,
                    angle / ANGLE_SCALE,
                    car.vx / VELOCITY_SCALE,
                    car.vy / VELOCITY_SCALE,
                    car.yaw_rate / YAW_RATE_SCALE,
                    ax / ACCEL_SCALE,
                    ay / ACCEL_SCALE,
                ]
            ),
        ]
    )
    return obs.astype(jnp.float32)


def _telemetry(track, ps: EnvState, angle, ax, ay, phys: dict, time) -> dict:
    car = ps.car
    tel = {
        "time": time,
        "episode_distance": ps.distance,
        "s": ps.s,
        "d": ps.d,
        "track_pos": trk.track_pos(track, ps.s, ps.d),
        "angle": angle,
        "x": car.x,
        "y": car.y,
        "yaw": car.yaw,
        "vx": car.vx,
        "vy": car.vy,
        "speed": jnp.sqrt(car.vx**2 + car.vy**2),
        "yaw_rate": car.yaw_rate,
        "ax": ax,
        "ay": ay,
        "lap_time": ps.lap_time,
    }
    for key in (
        "steer",
        "wheel_omega",
        "wheel_speed",
        "drive_torque",
        "brake_torque",
        "fz",
        "fx",
        "fy",
        "slip_ratio",
        "slip_angle",
        "gear",
        "engine_rpm",
    ):
        if key in phys:
            tel[key] = phys[key]
    return {k: _f32(v) for k, v in tel.items()}


def _zero_metrics() -> dict[str, jax.Array]:
    return {name: _f32(0.0) for name in METRICS}


def reset(
    params: dynamics.VehicleParams,
    track: trk.Track,
    config: EnvConfig,
    rng: jax.Array,
) -> State:
    """A new episode (pure function form of :meth:`RacingEnv.reset`).

    Standing start: CG on the start line (s = 0) at the road's centre, heading along
    the centre line, at rest; ``rng`` is unused. Random start: s uniform on [0,
    length), d uniform within ``random_offset`` of the half width, heading error
    uniform within ``random_heading``, forward speed uniform below the local limit
    ``sqrt(random_lateral_accel / max |curvature|)`` over the next
    ``random_lookahead`` metres (capped at ``random_max_speed``).
    """
    if config.start == "standing":
        s0, d0, dh, v0 = _f32(0.0), _f32(0.0), _f32(0.0), _f32(0.0)
    else:
        k_s, k_d, k_h, k_v = jax.random.split(rng, 4)
        s0 = jax.random.uniform(k_s, (), jnp.float32, 0.0, 1.0) * track.length
        u = jax.random.uniform(k_d, (), jnp.float32, -1.0, 1.0)
        half = jnp.where(
            u >= 0.0,
            trk.interp(track, track.width_left, s0),
            trk.interp(track, track.width_right, s0),
        )
        d0 = u * config.random_offset * half
        dh = jax.random.uniform(
            k_h, (), jnp.float32, -config.random_heading, config.random_heading
        )
        ahead = s0 + jnp.linspace(0.0, config.random_lookahead, 17)
        kappa = jnp.max(jnp.abs(trk.interp(track, track.curvature, ahead)))
        v_lim = jnp.sqrt(config.random_lateral_accel / jnp.maximum(kappa, 1e-6))
        v_lim = jnp.minimum(v_lim, config.random_max_speed)
        v0 = jax.random.uniform(k_v, (), jnp.float32) * v_lim
    return start_state(params, track, config, s0, d0, dh, v0)


def start_state(
    params: dynamics.VehicleParams,
    track: trk.Track,
    config: EnvConfig,
    s0: jax.Array,
    d0: jax.Array,
    dh: jax.Array,
    v0: jax.Array,
) -> State:
    """An episode's first state with the CG at arc length ``s0`` [m], lateral offset
    ``d0`` [m] (left positive), heading error ``dh`` [rad] and forward speed ``v0``
    [m/s] (float32 scalars). :func:`reset` draws these; an evaluation offsets a
    standing start by a millimetre with them."""
    # Centre-line point and direction at s0 from the segment it lies on.
    i = jnp.floor(jnp.mod(s0, track.length) / track.spacing).astype(jnp.int32)
    j = (i + 1) % track.n
    f = jnp.mod(s0, track.length) / track.spacing - i
    ex, ey = track.x[j] - track.x[i], track.y[j] - track.y[i]
    heading = jnp.arctan2(ey, ex)
    cx, cy = track.x[i] + f * ex, track.y[i] + f * ey
    x = cx - jnp.sin(heading) * d0
    y = cy + jnp.cos(heading) * d0
    car = dynamics.init_state(params, x, y, trk.wrap_angle(heading + dh), v0)
    s, d, angle = _frenet(track, car, s0)
    ps = EnvState(
        car=car,
        s=s,
        d=d,
        angle=angle,
        start_s=s,
        distance=_f32(0.0),
        steps=jnp.asarray(0, jnp.int32),
        episode_reward=_f32(0.0),
        lap_time=_f32(jnp.nan),
    )
    zero = _f32(0.0)
    obs = observe(track, params, ps, angle, zero, zero, config)
    phys = _zero_physics_info(params, car)
    info = {
        "telemetry": _telemetry(track, ps, angle, zero, zero, phys, zero),
        "truncation": zero,
    }
    return State(
        pipeline_state=ps,
        obs=obs,
        reward=zero,
        done=zero,
        metrics=_zero_metrics(),
        info=info,
    )


def _finite(x: jax.Array) -> jax.Array:
    if not jnp.issubdtype(x.dtype, jnp.floating):
        return x
    return jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def _tree_finite(tree) -> jax.Array:
    leaves = [
        jnp.all(jnp.isfinite(x))
        for x in jax.tree_util.tree_leaves(tree)
        if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return jnp.all(jnp.stack(leaves))


def integrate_substeps(params, config: EnvConfig, car0, controls, surface):
    """Stage 1 of `step`: ``config.substeps`` physics steps at constant controls and
    surface.

    Returns:
      (car1, phys, xs, ys, ax, ay): the car after the step, the last substep's
      ``info``, the positions after every substep ``[substeps]``, and the body's
      accelerations averaged over the substeps.
    """

    def body(car, _):
        car, phys = dynamics.step(params, car, controls, surface)
        return car, (car.x, car.y, phys["ax"], phys["ay"])

    # The last substep outside the scan, so that its info need not be carried.
    car_pre, (xs, ys, axs, ays) = jax.lax.scan(
        body, car0, None, length=config.substeps - 1
    )
    car1, phys = dynamics.step(params, car_pre, controls, surface)
    xs = jnp.append(xs, car1.x)
    ys = jnp.append(ys, car1.y)
    ax = (jnp.sum(axs) + phys["ax"]) / config.substeps
    ay = (jnp.sum(ays) + phys["ay"]) / config.substeps
    return car1, phys, xs, ys, ax, ay


def fall_back_if_non_finite(track, ps: EnvState, car1, phys, ax, ay):
    """Stage 2 of `step`: the step's Frenet pose, or, where anything came out NaN or
    infinite, the previous state (itself made finite: it is, unless handed in).

    Returns:
      (finite, car1, s1, d1, angle1, ax, ay, phys); ``finite`` False means the step
      fell back and the episode ends (``term_non_finite``).
    """
    car0 = ps.car
    s1, d1, angle1 = _frenet(track, car1, ps.s)
    finite = _tree_finite(car1) & jnp.isfinite(ax) & jnp.isfinite(ay)
    finite = finite & jnp.isfinite(s1) & jnp.isfinite(d1)
    car1 = jax.tree_util.tree_map(
        lambda a, b: jnp.where(finite, a, _finite(b)), car1, car0
    )
    s1 = jnp.where(finite, s1, _finite(ps.s))
    d1 = jnp.where(finite, d1, _finite(ps.d))
    angle1 = jnp.where(finite, angle1, _finite(ps.angle))
    ax = jnp.where(finite, ax, 0.0)
    ay = jnp.where(finite, ay, 0.0)
    phys = jax.tree_util.tree_map(lambda v: jnp.where(finite, v, 0.0), phys)
    return finite, car1, s1, d1, angle1, ax, ay, phys


def lap_time_at_finish(config, ps: EnvState, xs, ys, r_progress, finite):
    """Stage 3 of `step`: the lap time, interpolated inside the step at which the
    finish distance is crossed (NaN until then, then kept).

    The substeps' progress comes from their positions along the step's initial
    tangent, rescaled to the exact end-of-step progress ``r_progress``; the crossing
    is interpolated linearly within its substep.
    """
    car0 = ps.car
    distance = ps.distance + r_progress
    steps = ps.steps + 1
    time_prev = ps.steps.astype(jnp.float32) * config.dt
    time = steps.astype(jnp.float32) * config.dt
    h0 = car0.yaw - ps.angle
    along = (xs - car0.x) * jnp.cos(h0) + (ys - car0.y) * jnp.sin(h0)
    along = jnp.concatenate([jnp.zeros(1), along])
    total = along[-1]
    moving = jnp.abs(total) > 1e-6
    frac_path = jnp.where(
        moving,
        along / jnp.where(moving, total, 1.0),
        jnp.linspace(0.0, 1.0, along.size),
    )
    cum = ps.distance + frac_path * r_progress  # [substeps + 1]
    need = config.finish_distance
    crossed = (cum[1:] >= need) & (cum[:-1] < need)
    k = jnp.argmax(crossed)
    lo, hi = cum[k], cum[k + 1]
    frac = jnp.clip((need - lo) / jnp.where(hi > lo, hi - lo, 1.0), 0.0, 1.0)
    t_cross = time_prev + (k + frac) * dynamics.DT
    finished = distance >= need
    just_finished = finished & jnp.isnan(ps.lap_time) & finite
    return jnp.where(
        just_finished, jnp.where(jnp.any(crossed), t_cross, time), ps.lap_time
    )


def terminations(
    track,
    config: EnvConfig,
    ps: EnvState,
    car1,
    s1,
    d1,
    angle1,
    r_progress,
    r_act,
    finite,
):
    """Stage 4 of `step`: which of `TERMINATIONS` ends the episode (the first that
    holds, in that order) and its reward (Eq. 3; ``reward_non_finite`` after a
    fall-back).

    Returns:
      (flags [len(TERMINATIONS)] booleans, any_term, r_ter).
    """
    distance = ps.distance + r_progress
    steps = ps.steps + 1
    finished = distance >= config.finish_distance
    v_s = track_speed(track, s1, d1, angle1, car1.vx, car1.vy)
    tpos = trk.track_pos(track, s1, d1)
    episode_reward_pre = ps.episode_reward + r_progress - r_act
    conditions = jnp.stack(
        [
            finished,
            body_touches_barrier(track, s1, d1, angle1, config),
            jnp.abs(tpos) > config.off_track,
            jnp.cos(angle1) < 0.0,
            v_s < config.backwards_speed,
            (steps > config.low_progress_steps) & (episode_reward_pre < 0.0),
        ]
    )
    conditions = conditions & finite
    first = jnp.argmax(conditions)
    any_term = jnp.any(conditions)
    flags = (jnp.arange(len(TERMINATIONS)) == first) & any_term
    rewards = jnp.array([getattr(config, f"reward_{t}") for t in TERMINATIONS])
    r_ter = jnp.where(any_term, rewards[first], 0.0)
    r_ter = jnp.where(finite, r_ter, config.reward_non_finite)
    return flags, any_term, r_ter


def step(
    params: dynamics.VehicleParams,
    track: trk.Track,
    config: EnvConfig,
    state: State,
    action: jax.Array,
) -> State:
    """One agent step (pure function form of :meth:`RacingEnv.step`).

    The action's penalty and physics controls, then four stages that a test can call
    alone: `integrate_substeps`, `fall_back_if_non_finite`, `lap_time_at_finish`,
    `terminations`; then the rewards, the next observation and the telemetry.

    Args:
      params, track, config: the environment.
      state: the current `State` (its ``pipeline_state`` an `EnvState`).
      action: [A] the raw action (any real values; NaN/inf count as 0).

    Returns:
      The next `State`; ``done`` = terminated or truncated (time limit), with
      ``info["truncation"]`` = 1 only for the time limit.

    Raises:
      ValueError: (while tracing) an action of another size than ``config.car``'s,
        or ``params`` that are not the physics of ``config.car``.
    """
    cars.check_params(config.car, params)
    ps: EnvState = state.pipeline_state
    action = jnp.asarray(action, jnp.float32)
    finite_action = jnp.isfinite(action)
    action = jnp.where(finite_action, action, 0.0)
    # Eq. 2 on the action the agent sent (2 components for the pedal cars), the car
    # driven by its physics controls (the fixed split's pedal on all four wheels).
    r_act = action_penalty(action, config)
    controls = cars.controls(config.car, jnp.clip(action, -1.0, 1.0))
    surface = wheel_surface(params, track, ps.s, ps.d, ps.angle)

    car1, phys, xs, ys, ax, ay = integrate_substeps(
        params, config, ps.car, controls, surface
    )
    finite, car1, s1, d1, angle1, ax, ay, phys = fall_back_if_non_finite(
        track, ps, car1, phys, ax, ay
    )
    r_progress = wrap_progress(s1 - ps.s, track.length)
    lap_time = lap_time_at_finish(config, ps, xs, ys, r_progress, finite)
    flags, any_term, r_ter = terminations(
        track, config, ps, car1, s1, d1, angle1, r_progress, r_act, finite
    )

    steps = ps.steps + 1
    time = steps.astype(jnp.float32) * config.dt
    distance = jnp.where(finite, ps.distance + r_progress, _finite(ps.distance))
    r_progress = jnp.where(finite, r_progress, 0.0)
    reward = r_progress + r_ter - r_act
    terminated = any_term | ~finite
    truncated = (steps >= config.limit_steps) & ~terminated

    ps1 = EnvState(
        car=car1,
        s=s1,
        d=d1,
        angle=angle1,
        start_s=ps.start_s,
        distance=distance,
        steps=steps,
        episode_reward=ps.episode_reward + reward,
        lap_time=lap_time,
    )
    obs = observe(track, params, ps1, angle1, ax, ay, config)
    obs = jnp.where(jnp.isfinite(obs), obs, 0.0)

    metrics = {
        "reward_progress": r_progress,
        "reward_termination": r_ter,
        "reward_action": r_act,
        **{f"term_{t}": flags[i] for i, t in enumerate(TERMINATIONS)},
        "term_non_finite": ~finite,
        "nonfinite_actions": jnp.sum(~finite_action),
    }
    info = dict(state.info)
    info["telemetry"] = _telemetry(track, ps1, angle1, ax, ay, phys, time)
    info["truncation"] = _f32(truncated)
    return State(
        pipeline_state=ps1,
        obs=obs,
        reward=_f32(reward),
        done=_f32(terminated | truncated),
        # Keys wrappers added (brax's EvalWrapper adds "reward") are carried over.
        metrics={**state.metrics, **{k: _f32(v) for k, v in metrics.items()}},
        info=info,
    )


@jax.tree_util.register_pytree_node_class
class RacingEnv(Env):
    """brax `Env` for one car on one track (SPEC §4.1).

    The car parameters and the track are pytree leaves of the env (the config is
    static), so ``jax.jit(lambda env, s, a: env.step(s, a))`` traces them and they
    can be swapped or vmapped; closing over the env bakes them in as constants.

    Attributes:
      params: `a4wd_jax.dynamics.VehicleParams`.
      track: `a4wd_jax.track.Track`.
      config: `EnvConfig`.
    """

    def __init__(
        self, params: dynamics.VehicleParams, track: trk.Track, config: EnvConfig
    ):
        self.params = params
        self.track = track
        self.config = config

    def tree_flatten(self):
        return (self.params, self.track), self.config

    @classmethod
    def tree_unflatten(cls, config, children):
        return cls(children[0], children[1], config)

    def reset(self, rng: jax.Array) -> State:
        """A new episode; deterministic for a fixed ``rng``. See `reset`."""
        return reset(self.params, self.track, self.config, rng)

    def step(self, state: State, action: jax.Array) -> State:
        """One agent step of 0.05 s. See `step`."""
        return step(self.params, self.track, self.config, state, action)

    @property
    def observation_size(self) -> int:
        return OBSERVATION_SIZE

    @property
    def car(self) -> str:
        """The car kind: ``"active"``, ``"passive"`` or ``"fixed_split"``."""
        return self.config.car

    @property
    def action_size(self) -> int:
        """5 for the active car, 2 for the passive and the fixed-split car."""
        return cars.kind(self.config.car).action_size

    @property
    def action_names(self) -> tuple[str, ...]:
        """Names of the action's components, in order: ("steer", "FL", "FR", "RL",
        "RR") for the active car, ("steer", "pedal") for the other two."""
        return cars.kind(self.config.car).action_names

    @property
    def backend(self) -> str:
        return "a4wd_jax"

    @property
    def dt(self) -> float:
        """[s] agent step (0.05 s)."""
        return self.config.dt

    @property
    def reset_is_deterministic(self) -> bool:
        """True when ``reset`` ignores its key (standing starts): every fresh reset
        is then the same state, which the auto-reset wrapper computes only once."""
        return self.config.start == "standing"

    @property
    def episode_length(self) -> int:
        """Agent steps in the time limit (3000 for 150 s): brax's ``episode_length``."""
        limit = self.config.limit_steps
        return 3000 if math.isinf(limit) else int(limit)


def make_env(
    car: str | cars.Car = "active",
    track: str | Path | trk.Track = "brondehach",
    **overrides: Any,
) -> RacingEnv:
    """The racing environment of SPEC §4 (a ``brax.envs.base.Env``).

    Args:
      car: ``"active"`` (steer + 4 wheel torques), ``"passive"`` (steer + pedal:
        engine and gearbox) or ``"fixed_split"`` (steer + pedal: the active car's
        motors and brakes, the pedal on all four wheels); :data:`a4wd_jax.cars.KINDS`.
        Or a `a4wd_jax.cars.Car` (built once with `cars.build`, e.g. from other
        figures): its parameters and skid factor are used as they are.
      track: a shipped track name, a TORCS ``.xml`` / TUMFTM ``.csv`` / ``.npz`` path,
        or a `Track`.
      **overrides: fields of `EnvConfig` (e.g. ``finish_distance``, ``time_limit``,
        ``start="random"``, ``skid_factor``).

    Returns:
      The env (observation 28, action 5 or 2).

    Raises:
      ValueError: unknown car, unknown override, or a bad value (the message says
        which); `a4wd_jax.track.TrackError` (a ValueError) for a bad track.
    """
    names = {f.name for f in dataclasses.fields(EnvConfig)} - {"car"}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(
            f"unknown environment option(s) {unknown}: expected some of {sorted(names)}"
        )
    if isinstance(car, cars.Car):
        if overrides.get("skid_factor", car.skid_factor) != car.skid_factor:
            raise ValueError(
                f"skid_factor={overrides['skid_factor']!r} contradicts the Car's own "
                f"{car.skid_factor!r}: build the Car with it (cars.build)"
            )
        config = EnvConfig(
            car=car.name,
            skid_factor=car.skid_factor,
            **{k: v for k, v in overrides.items() if k != "skid_factor"},
        )
        params = car.params
    else:
        config = EnvConfig(car=car, **overrides)
        params = cars.make(car, skid_factor=config.skid_factor)
    if not isinstance(track, trk.Track):
        track = trk.load(track)
    return RacingEnv(params, track, config)
