"""g-g-v envelopes (SPEC §7): what each car's own model holds in a quasi-steady state.

For each car, at each speed of `speed_grid` and lateral acceleration, the largest
driving and braking longitudinal acceleration that the car's own model
(:mod:`a4wd_jax.dynamics`: tyres, load transfer, aero, powertrain) holds in a
quasi-steady state: a trim problem over the body slip, the road-wheel steering angle,
the four wheel slips and (pedal cars) the pedal, with the passive car's gear
enumerated, solved by SLSQP on Jacobians from ``jax.jacfwd`` in float64.
`compute_envelope` trims a grid into an `Envelope`; `envelope(name)` computes a car's
envelope once and caches it (looked up in memory, then in the tables shipped in
``a4wd_jax/data``, then in ``$A4WD_CACHE``); `hold` drives the model at a trim point
to check that it holds. The QSS lap built on it is `a4wd_jax.qss`'s.

Details (the trim's residuals, the lateral limit, the cache, the checks):
docs/references.md, "Envelopes and QSS lap".
"""

from __future__ import annotations

import bisect
import functools
import hashlib
import math
import os
import pathlib
import re
import tempfile
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import minimize

from a4wd_jax import cars, dynamics, tire
from a4wd_jax import powertrain as pt

ENVELOPE_VERSION = 5  # bump when the trim problem changes: part of the cache key
SPEEDS = tuple(float(v) for v in [1.0, *range(5, 90, 5)])  # [m/s] 1 stands for 0
N_LATERAL = 8  # lateral-acceleration fractions per speed (full grid)
_BOUND_BETA = 0.35  # [rad] body-slip search range
_MAX_KAPPA = 0.6
_LATERAL_FLOOR = -30.0  # [m/s^2] a_t bound of the lateral-limit trim (free in effect)
# Largest constraint violation of an accepted trim, in the scaled residuals: m/s^2,
# kN m of wheel torque, 0.1 of slip.
TOLERANCE = 1e-5
# Scales of the unknowns (beta, delta, four slips, pedal, a_n) for the solver.
_X_SCALE = np.array([0.1, 0.1, 0.02, 0.02, 0.02, 0.02, 1.0, 10.0, 1.0, 1.0])


def _f64(tree):
    def cast(a):
        a = jnp.asarray(a)
        return a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a

    return jax.tree_util.tree_map(cast, tree)


def peak_slip(params: dynamics.VehicleParams) -> float:
    """Combined slip at the peak of the tyre's force curve (from the model's shape)."""
    with jax.enable_x64(True):
        s = jnp.linspace(1e-3, 1.5, 150001, dtype=jnp.float64)
        f = tire.shape(s, _f64(params.tire))
        return float(s[jnp.argmax(f)])


# -- the trim residuals ------------------------------------------------------------
# x = (beta, delta, kappa_FL, kappa_FR, kappa_RL, kappa_RR, pedal, a_n,
#      LSD torque transfer front, rear [kN m] (passive; 0 otherwise))
_N_X = 10


def _trim_quantities(params, car: cars.CarKind, gear, v, s_peak, x):
    """Everything the trim problems need, as one vector (its Jacobian by jacfwd).

    Returns [a_t, a_n_model - a_n, Mz / (m l), torque residuals (4) or 0, torque
    margins (8), slip margins (4), LSD margins (2), omega (4), omega_e, gear_ok].
    """
    beta, delta, kappa, pedal, a_n = x[0], x[1], x[2:6], x[6], x[7]
    road = params.road
    m = params.mass
    r_w = params.wheel_radius
    vx, vy = v * jnp.cos(beta), v * jnp.sin(beta)
    r = a_n / v
    cos_d, sin_d = dynamics.wheel_steer_trig(delta, params)
    v_t, v_n = dynamics.wheel_velocities(params, vx, vy, r, cos_d, sin_d)
    v_reg2 = params.slip_speed**2
    omega = (v_t + kappa * jnp.sqrt(v_t * v_t + v_reg2)) / r_w
    sigma_y = v_n / jnp.sqrt(v_t * v_t + v_n * v_n + v_reg2)
    ax_c, ay_c = jnp.zeros_like(v), a_n
    for _ in range(8):  # loads at the trim's own accelerations: a fixed point
        f_z = dynamics.wheel_loads(params, vx, ax_c, ay_c)
        per_slip = tire.force_per_slip(kappa, sigma_y, f_z, road.friction, params.tire)
        f_t, f_n = per_slip * kappa, -per_slip * sigma_y
        fx, fy, mz = dynamics.body_forces(
            params, road, vx, vy, f_z, (f_t, f_n, cos_d, sin_d)
        )
        ax_c, ay_c = fx / m, fy / m
    a_t = ax_c * jnp.cos(beta) + ay_c * jnp.sin(beta)
    a_n_model = -ax_c * jnp.sin(beta) + ay_c * jnp.cos(beta)
    lever = params.wheel_x[0]

    t_brake = params.brake_torque
    if car.engine:
        train = params.powertrain
        g = jnp.asarray(gear, jnp.int32)
        ratio = pt.pick(train.gearbox.ratios, g) * train.gearbox.final_drive
        inertia = params.wheel_inertia / pt.pick(train.gearbox.efficiency, g)
        inertia = inertia + pt.pick(train.gearbox.inertia, g) * ratio * ratio / 4.0
    else:
        inertia = params.wheel_inertia
    # Wheel spin in equilibrium with the torque while the speed changes: the slip is
    # constant when omega grows as omega a_t / v, which takes the wheel's inertia
    # plus the lag of the 2 ms linearly implicit spin step (dt R k, k its stiffness).
    k = per_slip * r_w / jnp.sqrt(v_t * v_t + v_reg2)
    inertia = inertia + dynamics.DT * r_w * k
    t_req = r_w * f_t + inertia * omega * a_t / v
    omega_e = jnp.zeros_like(v)
    gear_ok = jnp.ones_like(v)
    lsd = jnp.ones(2, dtype=v.dtype)
    lsd_sign = jnp.zeros(2, dtype=v.dtype)
    lsd_comp = jnp.zeros(2, dtype=v.dtype)
    if car.per_wheel:  # a torque per wheel, each within its motor's and brake's
        t_max = pt.motor_torque_limit(omega, params.powertrain)
        residual = jnp.zeros(4, dtype=v.dtype)
        margins = jnp.concatenate([(t_max - t_req) / 1e3, (t_req + t_brake) / 1e3])
    elif not car.engine:  # one pedal on the four motors and brakes
        t_max = pt.motor_torque_limit(omega, params.powertrain)
        t_cmd = jnp.where(pedal > 0.0, pedal * t_max, pedal * t_brake)
        residual = (t_cmd - t_req) / 1e3
        margins = jnp.concatenate([omega, omega]) / 10.0  # rolling, not locked
    else:
        omega_mean = jnp.mean(omega)
        omega_e = jnp.maximum(omega_mean * ratio, train.engine.omega_idle)
        t_e = pt.engine_torque(omega_e, jnp.maximum(pedal, 0.0), train.engine)
        d = t_e * ratio
        front = pt.central_front_share(
            (omega[0] + omega[1]) / 2.0,
            (omega[2] + omega[3]) / 2.0,
            train.differentials,
        )
        axle = jnp.stack([d * front, d * (1.0 - front)])
        transfer = 1e3 * x[8:10]  # left minus right wheel torque of each axle
        t_cmd = jnp.repeat(axle / 2.0, 2) - jnp.maximum(-pedal, 0.0) * t_brake
        # The pull moves the two wheels' speeds by equal and opposite amounts each
        # step: as torques, in proportion to each wheel's effective inertia.
        w = inertia.reshape(2, 2) / jnp.sum(inertia.reshape(2, 2), 1, keepdims=True)
        t_cmd = t_cmd + jnp.stack(
            [
                transfer[0] * w[0, 0],
                -transfer[0] * w[0, 1],
                transfer[1] * w[1, 0],
                -transfer[1] * w[1, 1],
            ]
        )
        residual = (t_cmd - t_req) / 1e3
        limit = pt.lsd_slip_limit(axle, train.differentials)
        pairs = omega.reshape(2, 2)
        ratio_lr = jnp.abs(pairs[:, 0] - pairs[:, 1]) / jnp.sum(jnp.abs(pairs), 1)
        lsd = (limit - ratio_lr) * 10.0
        # the limited-slip pull passes torque to the slower wheel, only at the limit
        faster_left = (pairs[:, 0] - pairs[:, 1]) / jnp.sum(jnp.abs(pairs), 1)
        lsd_sign = -x[8:10] * faster_left * 10.0
        lsd_comp = x[8:10] * lsd
        margins = jnp.concatenate(
            [
                omega / 10.0,
                (train.engine.omega_limiter - omega_e)[None] / 100.0,
                jnp.ones(3, dtype=v.dtype),
            ]
        )
        state = pt.GearboxState(
            gear=g, shift_timer=jnp.zeros_like(v), engine_omega=omega_e
        )
        kept = pt.shift(state, omega_mean, train, dynamics.DT).gear == g
        gear_ok = kept.astype(v.dtype)
    slip = jnp.sqrt(kappa * kappa + sigma_y * sigma_y)
    slip_margin = (s_peak - slip) * 10.0
    return jnp.concatenate(
        [
            jnp.stack([a_t, a_n_model - a_n, mz / (m * lever)]),
            residual,
            margins,
            slip_margin,
            lsd,
            omega,
            jnp.stack([omega_e, gear_ok, ax_c, ay_c]),
            t_req,
            lsd_sign,
            lsd_comp,
        ]
    )


_IDX_RES = slice(3, 7)
_IDX_MARG = slice(7, 15)
_IDX_SLIP = slice(15, 19)
_IDX_LSD = slice(19, 21)
_IDX_OMEGA = slice(21, 25)
_IDX_OMEGA_E, _IDX_GEAR_OK, _IDX_AX, _IDX_AY = 25, 26, 27, 28
_IDX_TORQUE = slice(29, 33)
_ROWS_LSD_SIGN = [33, 34]  # inequalities
_ROWS_LSD_COMP = [35, 36]  # equalities (complementarity)


class _Trim:
    """Jitted values and Jacobians of the trim quantities for one car kind."""

    def __init__(self, name: str | cars.Car, params=None):
        name, params = cars.name_and_params(name, params)
        self.name = name
        self.kind = car = cars.kind(name)
        with jax.enable_x64(True):
            self.params = _f64(params)
        self.s_peak = peak_slip(self.params)
        lock = float(self.params.steer_lock)

        def values_and_jac(x, v, gear):
            fun = lambda z: _trim_quantities(  # noqa: E731
                self.params, car, gear, v, self.s_peak, z
            )
            return fun(x), jax.jacfwd(fun)(x)

        with jax.enable_x64(True):
            self._fn = jax.jit(values_and_jac)
        self.bounds = [
            (-_BOUND_BETA, _BOUND_BETA),
            (-lock, lock),
            *[(-_MAX_KAPPA, _MAX_KAPPA)] * 4,
            (0.0, 0.0) if car.per_wheel else (-1.0, 1.0),  # the pedal
            (0.0, 60.0),
            *[(-3.0, 3.0) if car.engine else (0.0, 0.0)] * 2,  # LSD transfers
        ]
        self._cache = (None, None)
        self.gears_at: dict[float, list[int]] = {}  # `_gears`, per speed

    def evaluate(self, x, v, gear):
        key = (tuple(np.round(x, 15)), v, gear)
        if self._cache[0] != key:
            with jax.enable_x64(True):  # numpy arguments: jit converts them itself
                val, jac = self._fn(
                    np.asarray(x, np.float64), np.float64(v), np.int32(gear)
                )
            self._cache = (key, (np.asarray(val), np.asarray(jac)))
        return self._cache[1]

    def solve(self, v, gear, mode, target, x0, lsd_mode=(False, False)):
        """One trim: ``mode`` "max"/"min" a_t at ``a_n = target``, or "lat" max a_n.

        Returns (x, quantities, feasible).
        """
        sc = _X_SCALE  # SLSQP works on x / sc: every unknown of order 1

        def ev(y):
            val, jac = self.evaluate(y * sc, v, gear)
            return val, jac * sc[None, :]

        if mode == "lat":

            def obj(y):
                return -y[7] * sc[7] / 10.0, -np.eye(_N_X)[7] * sc[7] / 10.0

        else:
            sign = 1.0 if mode == "max" else -1.0

            def obj(y):
                val, jac = ev(y)
                return -sign * val[0] / 10.0, -sign * jac[0] / 10.0

        eq_rows = [1, 2]
        if not self.kind.per_wheel:
            eq_rows += list(range(3, 7))
        ineq_rows = list(range(7, 19))
        bounds = list(self.bounds)
        for j, locked in enumerate(lsd_mode):
            # open: equal torques, speed ratio within the limit; locked: at the
            # limit, passing torque to the slower wheel
            if locked:
                eq_rows.append(19 + j)
                ineq_rows.append(_ROWS_LSD_SIGN[j])
            else:
                ineq_rows.append(19 + j)
                bounds[8 + j] = (0.0, 0.0)
        if mode == "lat":
            ineq_rows = [0, *ineq_rows]  # a_t >= target
        shift = np.zeros(len(ineq_rows))
        if mode == "lat":
            shift[0] = target  # _LATERAL_FLOOR: a_t free in effect
        cons = [
            {
                "type": "eq",
                "fun": lambda y: ev(y)[0][eq_rows],
                "jac": lambda y: ev(y)[1][eq_rows],
            },
            {
                "type": "ineq",
                "fun": lambda y: ev(y)[0][ineq_rows] - shift,
                "jac": lambda y: ev(y)[1][ineq_rows],
            },
        ]
        if mode != "lat":
            bounds[7] = (target, target)
        lo = np.array([b[0] for b in bounds]) / sc
        hi = np.array([b[1] for b in bounds]) / sc
        y0 = np.clip(np.asarray(x0, float) / sc, lo, hi)
        for _ in range(3):  # SLSQP restarted from its own answer until it is tight
            res = minimize(
                obj,
                y0,
                jac=True,
                method="SLSQP",
                bounds=list(zip(lo, hi, strict=True)),
                constraints=cons,
                options={"maxiter": 100, "ftol": 1e-12},
            )
            val, _ = ev(res.x)
            viol = max(
                np.max(np.abs(val[eq_rows])),
                -min(np.min(val[ineq_rows] - shift), 0.0),
            )
            if viol < TOLERANCE or viol > 1e-2:  # done, or not worth polishing
                break
            y0 = res.x
        x = res.x * sc
        feasible = bool(viol < TOLERANCE) and val[_IDX_GEAR_OK] > 0.5
        return x, val, feasible

    def start(self, v, a_n, mode, scale=1.0):
        """A fresh start: kinematic steering, slips and pedal of the right sign."""
        wheelbase = float(self.params.wheel_x[0] - self.params.wheel_x[2])
        delta = wheelbase * a_n / max(v, 1.0) ** 2
        k = {"max": 0.08, "min": -0.08, "lat": 0.01}[mode] * scale
        p = (
            {"max": 0.8, "min": -0.3, "lat": 0.1}[mode]
            if not self.kind.per_wheel
            else 0
        )
        beta = -0.02 * scale
        return np.array([beta, np.clip(delta, -0.3, 0.3), k, k, k, k, p, a_n, 0, 0])


def _gears(trim: _Trim, v: float) -> list[int]:
    """Passive car: the gears the automatic gearbox holds near speed v.

    A gear is tried when :func:`a4wd_jax.powertrain.shift` keeps it at a mean wheel
    speed within -3 .. +15 % of ``v / R`` (the wheel slips); the trim checks it again
    at its own wheel speeds.
    """
    if not trim.kind.engine:
        return [0]
    if v not in trim.gears_at:  # each trim of a row asks again at the row's speed
        trim.gears_at[v] = _gears_held(trim, v)
    return list(trim.gears_at[v])


def _gears_held(trim: _Trim, v: float) -> list[int]:
    """`_gears` of a car with an engine, computed (eagerly: a few small programs)."""
    train = trim.params.powertrain
    n = int(train.gearbox.ratios.shape[0])
    omega = v / float(np.mean(trim.params.wheel_radius))
    kept = set()
    with jax.enable_x64(True):
        for g in range(n):
            state = pt.GearboxState(
                gear=jnp.int32(g),
                shift_timer=jnp.float64(0.0),
                engine_omega=jnp.float64(0.0),
            )
            for f in (0.97, 1.0, 1.05, 1.15):
                new = pt.shift(state, jnp.float64(omega * f), train, dynamics.DT)
                ratio = float(train.gearbox.ratios[g] * train.gearbox.final_drive)
                below = omega * f * ratio < float(train.engine.omega_limiter)
                if int(new.gear) == g and below:
                    kept.add(g)
    return sorted(kept) or list(range(n))


# Passive car: the limited-slip differentials open, or locked at their speed-ratio
# limit (tried below this speed, where a corner's wheel-speed difference reaches it).
_LSD_MODES = ((False, False), (True, True), (False, True), (True, False))
_LSD_LOCK_SPEED = 35.0


def _best(trim, v, mode, target, starts):
    best = None
    modes = _LSD_MODES[:1]
    if trim.kind.engine and v <= _LSD_LOCK_SPEED and (mode == "lat" or target):
        modes = _LSD_MODES
    combos = [(g, m) for g in _gears(trim, v) for m in modes]
    for gear, lsd_mode in combos:
        for x0 in starts:
            x, val, ok = trim.solve(v, gear, mode, target, x0, lsd_mode)
            if not ok:
                continue
            score = {"lat": x[7], "max": val[0], "min": -val[0]}[mode]
            if best is None or score > best[0] + 1e-9:
                best = (score, x, val, gear)
    return best


@dataclass(frozen=True)
class TrimPoint:
    """One trimmed quasi-steady state (for simulation and checks)."""

    car: str
    v: float  # [m/s]
    a_t: float  # [m/s^2] along the path
    a_n: float  # [m/s^2] across it (left positive)
    x: np.ndarray  # beta, delta, kappa (4), pedal, a_n
    gear: int  # passive car's gear index (0 = first); 0 otherwise
    omega: np.ndarray  # [rad/s] wheel spins (4,)
    omega_e: float  # [rad/s] engine speed (passive)
    ax_car: float  # [m/s^2] car-frame accelerations (drive the loads)
    ay_car: float
    torque: np.ndarray  # [N m] net torque on each wheel (drive - brake), (4,)


def _point(name, v, best) -> TrimPoint:
    _, x, val, gear = best
    return TrimPoint(
        car=name,
        v=v,
        a_t=float(val[0]),
        a_n=float(x[7]),
        x=np.array(x),
        gear=gear,
        omega=np.array(val[_IDX_OMEGA]),
        omega_e=float(val[_IDX_OMEGA_E]),
        ax_car=float(val[_IDX_AX]),
        ay_car=float(val[_IDX_AY]),
        torque=np.array(val[_IDX_TORQUE]),
    )


@dataclass(frozen=True)
class Envelope:
    """A car's g-g-v envelope on a grid (a_y >= 0; symmetric in a_y)."""

    car: str
    v: np.ndarray  # [nv] m/s (the first, 1 m/s, stands for standstill)
    fraction: np.ndarray  # [nf] a_y / a_y,max(v) of the grid's columns
    a_y_max: np.ndarray  # [nv] steady-cornering lateral limit (a_x_max 0 there)
    a_y: np.ndarray  # [nv, nf] fraction * a_y_max
    a_x_max: np.ndarray  # [nv, nf] largest driving acceleration
    a_x_min: np.ndarray  # [nv, nf] largest braking (most negative) acceleration

    def lateral_limit(self, v):
        """a_y,max at speed(s) v (linear in v; constant below the first grid speed)."""
        return np.interp(v, self.v, self.a_y_max)

    def _lookup(self, table, v, a_y):
        """Linear in v between grid speeds; across the lateral columns linear in
        ``w = sqrt(1 - f^2)`` (``f = a_y / a_y,max``), the coordinate in which a
        friction ellipse ``a_x = A sqrt(1 - f^2)`` is a straight line: linear in
        ``f`` the chord between columns cut the limits near ``a_y,max`` by up to
        10 % (measured against direct trims; in ``w`` the tables agree with them
        within 2 % there, mostly below)."""
        if np.ndim(v) == 0 and np.ndim(a_y) == 0:
            return self._lookup_one(table, float(v), float(a_y))
        v = np.clip(np.asarray(v, float), self.v[0], self.v[-1])
        f = np.clip(np.abs(a_y) / self.lateral_limit(v), 0.0, 1.0)
        w = np.sqrt(1.0 - f * f)
        w_cols = self._w_columns
        i = np.clip(np.searchsorted(self.v, v, side="right") - 1, 0, len(self.v) - 2)
        t = (v - self.v[i]) / (self.v[i + 1] - self.v[i])
        lo = np.array(
            [
                np.interp(wi, w_cols, table[k][::-1])
                for wi, k in zip(np.atleast_1d(w), np.atleast_1d(i), strict=True)
            ]
        )
        hi = np.array(
            [
                np.interp(wi, w_cols, table[k + 1][::-1])
                for wi, k in zip(np.atleast_1d(w), np.atleast_1d(i), strict=True)
            ]
        )
        out = (1.0 - np.atleast_1d(t)) * lo + np.atleast_1d(t) * hi
        return out.reshape(np.shape(v)) if np.ndim(v) else float(out[0])

    @functools.cached_property
    def _w_columns(self) -> np.ndarray:
        """The lateral columns' ``w = sqrt(1 - f^2)``, increasing (``_lookup``)."""
        return np.sqrt(1.0 - np.clip(self.fraction, 0.0, 1.0) ** 2)[::-1]

    def _lookup_one(self, table, v: float, a_y: float) -> float:
        """``_lookup`` at one point, step for step the same float64 arithmetic
        without the array wrapping (the QSS lap's forward-backward pass asks for
        some 60,000 single points; tests/test_references.py checks it bit for
        bit)."""
        v = min(max(v, float(self.v[0])), float(self.v[-1]))
        f = min(max(abs(a_y) / float(np.interp(v, self.v, self.a_y_max)), 0.0), 1.0)
        w = math.sqrt(1.0 - f * f)
        i = min(max(bisect.bisect_right(self.v, v) - 1, 0), len(self.v) - 2)
        v_i, v_j = float(self.v[i]), float(self.v[i + 1])
        t = (v - v_i) / (v_j - v_i)
        lo = float(np.interp(w, self._w_columns, table[i][::-1]))
        hi = float(np.interp(w, self._w_columns, table[i + 1][::-1]))
        return (1.0 - t) * lo + t * hi

    def drive_limit(self, v, a_y):
        """Largest a_x at (v, a_y), bilinear in (v, a_y / a_y,max(v))."""
        return self._lookup(self.a_x_max, v, a_y)

    def brake_limit(self, v, a_y):
        """Most negative a_x at (v, a_y)."""
        return self._lookup(self.a_x_min, v, a_y)

    def arrays(self):
        """(v, a_y, a_x_max, a_x_min)."""
        return self.v, self.a_y, self.a_x_max, self.a_x_min


def _lateral_trim(trim: _Trim, v: float):
    """The lateral limit at speed v with a_t free (:data:`_LATERAL_FLOOR`): coasting,
    drag and rolling resistance slow the car for nothing and leave the tyres' grip to
    cornering (at 55 m/s 3 % more a_n than at a_t >= 0, at a_t = -2.7 m/s^2 for the
    active car)."""
    straight = _best(
        trim, v, "max", 0.0, [trim.start(v, 0.0, "max", s) for s in (1.0, 0.4, 0.1)]
    )
    if straight is None:
        raise RuntimeError(f"{trim.name}: no straight-line trim at {v} m/s")
    guess = 9.81 * 1.5
    guesses = [guess, 0.5 * guess, min(guess, 0.2 * v * v), min(guess, 0.05 * v * v)]
    starts = [trim.start(v, g, "lat") for g in guesses]
    lat = _best(trim, v, "lat", _LATERAL_FLOOR, starts)
    if lat is None:
        raise RuntimeError(f"{trim.name}: no lateral trim at {v} m/s")
    return lat


def _longitudinal_row(trim: _Trim, v: float, mode: str, fraction, lat):
    """[nf] the largest (``mode`` "max") or most negative ("min") a_t at each lateral
    fraction of ``lat``'s limit, each trim started from its neighbour's answer;
    ``nan`` where no start solved (filled by :func:`compute_envelope`).

    Returns:
      (row, the :class:`TrimPoint` of each solved fraction).
    """
    nf = len(fraction)
    row = np.zeros(nf)
    points = []
    prev = None
    for j in range(nf - 1, -1, -1) if mode == "max" else range(nf):
        a_n = fraction[j] * lat[1][7]
        starts = [trim.start(v, a_n, mode), trim.start(v, a_n, mode, 0.4)]
        starts.append(lat[1].copy())
        starts[2][7] = a_n
        if prev is not None:
            p = prev.copy()
            p[7] = a_n
            starts.insert(0, p)
        best = _best(trim, v, mode, a_n, starts)
        if best is None:
            extra = [trim.start(v, a_n, mode, c) for c in (0.1, 2.0)]
            best = _best(trim, v, mode, a_n, extra)
        if best is None:
            if j == nf - 1:
                best = lat  # the lateral limit itself
            else:  # filled from the neighbouring fractions below
                row[j] = np.nan
                continue
        prev = best[1]
        row[j] = best[2][0]
        points.append(_point(trim.name, v, best))
    return row, points


def _envelope_row(trim: _Trim, v: float, fraction):
    """One speed's row of the envelope: (a_y_max, a_x_max row, a_x_min row, points).

    It depends on nothing but the car, ``v`` and ``fraction``: rows trimmed apart
    and put together equal a grid trimmed at once (:func:`compute_envelope`'s
    ``reuse``).
    """
    lat = _lateral_trim(trim, v)
    hi, hi_points = _longitudinal_row(trim, v, "max", fraction, lat)
    lo, lo_points = _longitudinal_row(trim, v, "min", fraction, lat)
    for row in (hi, lo):  # a point no start solved: between its neighbours
        bad = np.isnan(row)
        if bad.any():
            row[bad] = np.interp(fraction[bad], fraction[~bad], row[~bad])
    return lat[1][7], hi, lo, [_point(trim.name, v, lat), *hi_points, *lo_points]


def lateral_fractions(n_lateral: int) -> np.ndarray:
    """[n] the grid's columns, a_y / a_y,max(v): denser towards the lateral limit."""
    return 1.0 - (1.0 - np.linspace(0.0, 1.0, n_lateral)) ** 2


def compute_envelope(
    name: str,
    speeds=SPEEDS,
    n_lateral: int = N_LATERAL,
    params=None,
    keep_points: bool = False,
    reuse: Envelope | None = None,
):
    """Trim the car ``name`` on a (speed, lateral fraction) grid.

    Args:
      reuse: an envelope of the same car, parameters and :data:`ENVELOPE_VERSION`
        with the same lateral fractions (another speed grid): its rows at speeds of
        this grid are copied instead of trimmed (:func:`_envelope_row`; the caller
        vouches for the match, as :func:`envelope` does by the file's key). Not
        with ``keep_points``.

    Returns:
      The :class:`Envelope` (and the list of :class:`TrimPoint` if ``keep_points``).
    """
    if isinstance(name, cars.Car):  # its own parameters, as they are
        name, params = name.name, name.params
    trim = _trim_for(name, params)
    fraction = lateral_fractions(n_lateral)
    speeds = np.asarray(speeds, float)
    if reuse is not None and (
        keep_points
        or reuse.car != name
        or not np.array_equal(np.asarray(reuse.fraction), fraction)
    ):
        raise ValueError(
            f"compute_envelope({name!r}): reuse= needs the same car and "
            f"{n_lateral} lateral fractions, without keep_points"
        )
    old = {} if reuse is None else {float(v): i for i, v in enumerate(reuse.v)}
    nv, nf = len(speeds), len(fraction)
    a_y_max = np.zeros(nv)
    a_x = {"max": np.zeros((nv, nf)), "min": np.zeros((nv, nf))}
    points = []
    for i, v in enumerate(speeds):
        if float(v) in old:
            k = old[float(v)]
            a_y_max[i] = reuse.a_y_max[k]
            a_x["max"][i], a_x["min"][i] = reuse.a_x_max[k], reuse.a_x_min[k]
            continue
        a_y_max[i], a_x["max"][i], a_x["min"][i], row_points = _envelope_row(
            trim, float(v), fraction
        )
        points += row_points
    env = Envelope(
        car=name,
        v=speeds,
        fraction=fraction,
        a_y_max=a_y_max,
        a_y=fraction[None, :] * a_y_max[:, None],
        a_x_max=a_x["max"],
        a_x_min=a_x["min"],
    )
    return (env, points) if keep_points else env


_TRIMS: dict[str, _Trim] = {}


def _trim_for(name: str | cars.Car, params=None) -> _Trim:
    if params is not None or isinstance(name, cars.Car):
        return _Trim(name, params)
    if name not in _TRIMS:
        _TRIMS[name] = _Trim(name)
    return _TRIMS[name]


def top_speed(
    name: str, params=None, lo: float = 60.0, hi: float = 95.0, tol: float = 0.01
) -> float:
    """[m/s] where the trimmed straight-line driving limit is 0 (drive = drag)."""
    trim = _trim_for(name, params)

    def drive(v):
        b = _best(
            trim,
            v,
            "max",
            0.0,
            [trim.start(v, 0.0, "max", 0.1), trim.start(v, 0.0, "max", 0.4)],
        )
        return -1.0 if b is None else b[2][0]

    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if drive(mid) > 0.0 else (lo, mid)
        if hi - lo < tol:
            break
    return 0.5 * (lo + hi)


# Passive car: extra grid speeds in each gear, as fractions of the speed where the
# engine reaches its limiter in that gear (wheels rolling): the engine map's kinks at
# 7000 and 8000 rpm of the 8500 rpm limiter (the torque's slope triples at 8000) as
# the wheels' slip moves them (the 8000 rpm kink at 0.90 for 4.6 % slip, 0.915 for
# 3 %, the first gear's at full throttle, 0.93 for 1.2 %, the third gear's, and
# 8.0 / 8.5 rolling), and both sides of the jump at the limiter (the gearbox shifts
# up there, 2-4 % of speed below the rolling figure as the slip moves it; densely).
_PASSIVE_KNOTS = (
    0.82,
    0.90,
    0.915,
    0.93,
    8.0 / 8.5,
    0.96,
    0.97,
    0.975,
    0.98,
    0.985,
    1.01,
)


def speed_grid(name: str, params=None) -> tuple[float, ...]:
    """The envelope's speeds for car ``name``: :data:`SPEEDS`, plus for the passive
    car the kinks and jumps of its full-throttle limit (:data:`_PASSIVE_KNOTS` in
    every gear below the top grid speed).

    The table is linear in speed between grid speeds; with :data:`SPEEDS` alone the
    passive car's laps accelerated up to 7.9 % beyond it between 20 and 34 m/s
    (gear changes), the electric cars' laps stay within 1.7 %. Without the knots at
    0.915 and 0.93 the table's driving limit lay 1.0 % below a direct trim at
    23.73 m/s (first gear, 8050 rpm) and 0.6 % at 32.41 m/s (second gear), and a
    committed lap's quasi-steady sample 3.3 % beyond the table.
    """
    name, params = cars.name_and_params(name, params)
    if not cars.kind(name).engine:
        return SPEEDS
    train = params.powertrain
    ratios = np.asarray(train.gearbox.ratios) * float(train.gearbox.final_drive)
    r = float(np.mean(params.wheel_radius))
    v_lim = float(train.engine.omega_limiter) / ratios * r
    extra = [f * v for v in v_lim for f in _PASSIVE_KNOTS if f * v < SPEEDS[-1]]
    grid = sorted(SPEEDS)
    for v in sorted(extra):
        if min(abs(v - g) for g in grid) > 0.1:
            grid.append(round(float(v), 2))
            grid.sort()
    return tuple(float(v) for v in grid)


def params_key(name: str, params=None, **grid) -> str:
    """Hash of the car's parameters, the grid and :data:`ENVELOPE_VERSION`."""
    name, params = cars.name_and_params(name, params)
    h = hashlib.sha256(f"{name}|{ENVELOPE_VERSION}|{sorted(grid.items())}".encode())
    for leaf in jax.tree_util.tree_leaves(params):
        a = np.asarray(leaf)
        h.update(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()[:16]


_MEMORY: dict[str, Envelope] = {}


def cache_dir() -> pathlib.Path:
    """``$A4WD_CACHE`` or ``~/.cache/a4wd_jax``."""
    return pathlib.Path(
        os.environ.get("A4WD_CACHE", pathlib.Path.home() / ".cache" / "a4wd_jax")
    )


SHIPPED_DIR = pathlib.Path(__file__).resolve().parent / "data"  # the package's tables


def envelope_file(name: str, key: str) -> str:
    """The file name of car ``name``'s envelope with parameter hash ``key``."""
    return f"envelope-{name}-{key}.npz"


def save_envelope(env: Envelope, path) -> None:
    """Write ``env`` to ``path`` atomically: a temporary file of this writer's own
    (hidden, so that no reader's glob sees it half written), then a rename."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(
                f,
                v=env.v,
                fraction=env.fraction,
                a_y_max=env.a_y_max,
                a_y=env.a_y,
                a_x_max=env.a_x_max,
                a_x_min=env.a_x_min,
            )
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def envelope(
    name: str | cars.Car,
    speeds=None,
    n_lateral: int = N_LATERAL,
    params=None,
    disk: bool = True,
) -> Envelope:
    """The car's envelope, cached in memory and on disk by its parameters' hash.

    Looked up in the package's shipped tables (:data:`SHIPPED_DIR`, the default
    grid of the three cars, written by ``experiments/envelope_figure.py``), then in
    :func:`cache_dir`, else trimmed (only the speeds a table of the same car and
    parameters on another grid lacks) and written there. The key covers every parameter
    leaf, the grid and :data:`ENVELOPE_VERSION`, so a changed car or grid recomputes
    instead of reading a stale file. ``speeds`` defaults to :func:`speed_grid`.

    ``name`` is a car kind (its parameters ``params``, default `cars.make`'s) or a
    `cars.Car`, whose parameters are used as they are.
    """
    explicit = params is not None or isinstance(name, cars.Car)
    name, params = cars.name_and_params(name, params)
    speeds = speed_grid(name, params) if speeds is None else speeds
    speeds = tuple(float(v) for v in speeds)  # the key's spelling of the grid
    key = params_key(name, params, speeds=tuple(speeds), n_lateral=n_lateral)
    if key in _MEMORY:
        return _MEMORY[key]
    file = envelope_file(name, key)
    found = [d / file for d in (SHIPPED_DIR, cache_dir()) if (d / file).exists()]
    if disk and found:
        env = _load_envelope(name, found[0])
    else:
        reuse = _reusable_envelope(name, params, n_lateral, speeds) if disk else None
        own = params if explicit else None  # None: the kind's cached trim problem
        env = compute_envelope(name, speeds, n_lateral, own, reuse=reuse)
        if disk:
            save_envelope(env, cache_dir() / file)
    _MEMORY[key] = env
    return env


def _load_envelope(name: str, path) -> Envelope:
    with np.load(path) as d:
        return Envelope(car=name, **{k: d[k] for k in d.files})


def shipped_path(name: str, params=None) -> pathlib.Path:
    """Where the package ships car ``name``'s table with ``params`` on the default
    grid (:data:`SHIPPED_DIR`; the file need not exist)."""
    name, params = cars.name_and_params(name, params)
    speeds = tuple(float(v) for v in speed_grid(name, params))
    key = params_key(name, params, speeds=speeds, n_lateral=N_LATERAL)
    return SHIPPED_DIR / envelope_file(name, key)


def shipped_envelope(name: str, params=None) -> Envelope | None:
    """The package's shipped table of car ``name`` with ``params`` on the default
    grid (:func:`shipped_path`), or ``None`` where none is shipped; never trims
    (``experiments/envelope_figure.py`` ships the tables)."""
    name, params = cars.name_and_params(name, params)
    path = shipped_path(name, params)
    return _load_envelope(name, path) if path.exists() else None


def _reusable_envelope(name, params, n_lateral, speeds) -> Envelope | None:
    """A table on disk of the same car, parameters, version and lateral fractions on
    another speed grid (its file's key recomputed from its own grid matches),
    sharing the most speeds with ``speeds``: a new grid trims only its new speeds.
    Files that do not read as a table are passed over."""
    fraction = lateral_fractions(n_lateral)
    pattern = re.compile(rf"envelope-{re.escape(name)}-[0-9a-f]{{16}}\.npz")
    best, shared = None, 0
    for d in (SHIPPED_DIR, cache_dir()):
        for path in sorted(d.glob(f"envelope-{name}-*.npz")):
            if not pattern.fullmatch(path.name):
                continue
            try:
                env = _load_envelope(name, path)
            except Exception:  # noqa: BLE001 - truncated, empty or foreign: skip
                continue
            grid = tuple(float(v) for v in env.v)
            own = params_key(name, params, speeds=grid, n_lateral=len(env.fraction))
            n = len(set(grid) & set(speeds))
            ok = path.name == envelope_file(name, own)
            ok = ok and np.array_equal(np.asarray(env.fraction), fraction)
            if ok and n > shared:
                best, shared = env, n
    return best


# -- holding a trimmed point in simulation ------------------------------------------


def hold(point: TrimPoint, params=None, duration: float = 0.1):
    """Run :func:`dynamics.step` from the trimmed state with its controls held.

    Returns:
      (a_t, a_n) [m/s^2] per step, along and across the velocity (float64).
    """
    name, params = cars.name_and_params(point.car, params)
    car = cars.kind(name)
    with jax.enable_x64(True):
        p = _f64(params)
        beta, delta, pedal = point.x[0], point.x[1], point.x[6]
        v = point.v
        if car.engine:
            drive = pt.GearboxState(
                gear=jnp.int32(point.gear),
                shift_timer=jnp.float64(0.0),
                engine_omega=jnp.float64(point.omega_e),
            )
        else:
            drive = pt.MotorState()
        f64 = jnp.float64
        state = dynamics.VehicleState(
            x=f64(0.0),
            y=f64(0.0),
            yaw=f64(0.0),
            vx=f64(v * np.cos(beta)),
            vy=f64(v * np.sin(beta)),
            yaw_rate=f64(point.a_n / v),
            wheel_omega=jnp.asarray(point.omega, f64),
            steer=f64(delta),
            ax=f64(point.ax_car),
            ay=f64(point.ay_car),
            powertrain=drive,
        )
        steer = delta / float(p.steer_lock)
        if car.per_wheel:
            omega = jnp.asarray(point.omega)
            t_req = point.torque
            t_max = np.asarray(pt.motor_torque_limit(omega, p.powertrain))
            act = np.where(
                t_req >= 0, t_req / t_max, t_req / np.asarray(p.brake_torque)
            )
            controls = jnp.asarray([steer, *act], f64)
        elif not car.engine:  # one pedal on the four motors
            controls = jnp.asarray([steer, pedal, pedal, pedal, pedal], f64)
        else:
            controls = jnp.asarray([steer, pedal], f64)
        n = int(round(duration / dynamics.DT))
        _, info = jax.jit(dynamics.rollout)(p, state, jnp.tile(controls, (n, 1)))
        ax, ay = np.asarray(info["ax"]), np.asarray(info["ay"])
        b = np.arctan2(np.asarray(info["vy"]), np.asarray(info["vx"]))
    return ax * np.cos(b) + ay * np.sin(b), -ax * np.sin(b) + ay * np.cos(b)
