"""The scripted centre-line driver laps brondehach with both cars, in the time that
an independent point-mass model of the same driver predicts.

The prediction (`predicted_lap`) uses numpy only and none of the env, lidar, dynamics,
baselines or powertrain code: the track's arrays, the car's figures, and the driver's
speed law as `a4wd_jax.baselines` documents it (``DriverGains``' defaults, restated
here). It puts the car on the centre line, heading along it, and

1. casts the three central lidar rays (0 and +-11.25 deg) from every centre-line
   sample to the edge polylines (the edge segments within 448 samples of arc, as the
   lidar does; capped at 300 m), ``D`` = the longest;
2. runs the driver's law at the agent rate (20 Hz, held for 25 physics steps of
   2 ms): ``v_t = min(60, sqrt(2 * 7 (D - 12)) + 5)``, pedal
   ``clip(0.4 (v_t - v), -0.3, 1)``, on all four wheels (active car) or as the pedal
   (passive car);
3. integrates ``(m + sum I_w / R^2) dv/dt = F_drive - F_brake - c_d v^2 - c_rr F_z``
   with ``ds/dt = v`` from rest at the start line, and reads the lap time where
   ``s`` reaches the env's finish distance (3900 m of centre line, Eq. 1's progress;
   the env interpolates it inside the agent step, so does the model inside its
   physics step). Active car: every wheel ``pedal min(T_peak, P_peak / omega)`` with
   ``omega = v / R`` (no slip). Passive car: car7's engine table with TORCS's engine
   braking ``T = T_tab (a (1 + K) - K)``, the automatic gearbox (the gear with the
   most wheel torque, 3 % hysteresis, 4 % downshift margin below the limiter, no
   torque for the 0.15 s shift time), the gear inertia and efficiency on the wheels.
   Braking: ``pedal x T_brake / R`` on every wheel.

What it leaves out, and why the simulated lap must be slower by a few per cent:

* the car's own pose: the real rays start at the CG and point along its yaw, which
  swings off the centre line's heading in the bends (up to 18 deg on this lap), so
  the forward rays meet the outside edge earlier; the free distance, and with it the
  speed target, is lower just where the law brakes;
* cornering drag: the tyres' slip angles turn part of the lateral force backwards
  (``~ a_y alpha``, about 0.3-0.5 m/s^2 at 10 m/s^2 and 3 deg), and the steered front
  wheels add ``F_y sin(delta)``;
* longitudinal tyre slip: under drive the wheels spin faster than ``v / R``, so the
  motors (above 21 m/s) and the engine give their power at a higher ``omega``, and
  braking force falls short of ``T_brake / R`` by the slip as well (1-2 %);
* the car weaves about the centre line under the Stanley law, which the progress
  (centre-line arc length) does not count.

Every one of these slows the car; none of them speeds it up (the lag of the
proportional law and the 20 Hz hold are in the model). At the measured 114.9 s and
117.4 s the model (111.2 s, 113.6 s) is 3.3 % fast for both cars, and the shortfall
builds up in the bends (the active car: 0.05 s over the 1500-1750 m straight, 0.7 s
over the 2500-3000 m bends, where the sim takes the slowest bend 4.5 m/s slower),
which points at the rays' pose and cornering drag, not the powertrain. The tolerance is
one-sided: the lap must lie between 0.5 % below the model (the integration and the
ray cast's own error: the cast is exact on the polylines, the 2 ms step is the env's
own) and 6 % above it (the omitted effects: the pose of the rays and
cornering drag, each up to ~2-3 % of a lap spent mostly in bends, and the slip 1-2 %
of the time on power or brakes).

Both cars carry the same driver, chassis, tyres and speed targets, so the omitted
effects shift both laps alike: the gap between them is the model's gap (2.4 s, from
the passive car's gear shifts, lower torque from rest and engine braking) within
1 s (the model's 3.3 % shortfall taken on one car and not the other would be 0.1 s of
gap; the passive car's own omissions, the clutch slip from rest and the coupler's
torque split under wheel spin, are worth a few tenths of a second).
"""

from __future__ import annotations

import functools
import math

import jax
import numpy as np
import pytest

from a4wd_jax import baselines, cars, make_env
from a4wd_jax import track as trk

# The driver's speed law (a4wd_jax.baselines.DriverGains defaults).
DECEL, MARGIN, V_MAX, K_V, MAX_BRAKE = 7.0, 12.0, 60.0, 0.4, 0.3
RAY_ANGLES = np.deg2rad([-11.25, 0.0, 11.25])  # the three central rays
RAY_CAP = 300.0  # [m]
WINDOW = 448  # [samples] edge segments a ray can meet, either side (lidar module doc)
FINISH = 3900.0  # [m] the env's finish distance (centre-line progress)
AGENT_DT, SUBSTEPS = 0.05, 25  # [s], [-] the env's rates (SPEC §1)
G = 9.80665

# Tolerances (module doc): the lap lies within [-0.5 %, +6 %] of the model, and the
# passive-minus-active gap within 1 s of the model's.
BELOW, ABOVE, GAP_TOL = 0.005, 0.06, 1.0


def free_distance(t) -> np.ndarray:
    """[m] per centre-line sample: the longest of the three central rays, cast from the
    sample along the centre line's heading to the edge polylines."""
    x, y, h = (np.asarray(a, float) for a in (t.x, t.y, t.heading))
    nx, ny = -np.sin(h), np.cos(h)
    wl, wr = np.asarray(t.width_left, float), np.asarray(t.width_right, float)
    edges = [(x + nx * wl, y + ny * wl), (x - nx * wr, y - ny * wr)]
    n = x.size
    offsets = np.arange(-WINDOW, WINDOW + 1)
    ray = np.full((RAY_ANGLES.size, n), RAY_CAP)
    for r, angle in enumerate(RAY_ANGLES):
        ux, uy = np.cos(h + angle), np.sin(h + angle)
        for ex, ey in edges:
            for start in range(0, n, 500):
                i = np.arange(start, min(start + 500, n))
                j = (i[:, None] + offsets) % n  # segment j: edge point j to j + 1
                k = (j + 1) % n
                ax, ay = ex[j] - x[i, None], ey[j] - y[i, None]
                bx, by = ex[k] - ex[j], ey[k] - ey[j]
                u, v = ux[i, None], uy[i, None]
                den = u * by - v * bx
                safe = np.where(np.abs(den) > 1e-12, den, np.inf)
                along = (ax * by - ay * bx) / safe  # distance along the ray
                frac = (ax * v - ay * u) / safe  # position on the segment
                hit = (along > 0.0) & (frac >= 0.0) & (frac <= 1.0)
                nearest = np.where(hit, along, RAY_CAP).min(axis=1)
                ray[r, i] = np.minimum(ray[r, i], nearest)
    return ray.max(axis=0)


@functools.cache
def predicted_lap(car: str) -> float:
    """[s] the point-mass model's lap (module doc) of car ``car`` on brondehach."""
    t = trk.load("brondehach")
    s_grid, length = np.asarray(t.s, float), float(t.length)
    free = free_distance(t)
    p = cars.make(car)  # the car's figures
    m = float(p.mass)
    drag = float(p.drag_coefficient)
    downforce = float(np.sum(p.downforce))
    crr = float(p.road.rolling_resistance[0])
    radius = np.asarray(p.wheel_radius, float)
    brake_force = float(np.sum(np.asarray(p.brake_torque, float) / radius))
    wheel_mass = np.asarray(p.wheel_inertia, float) / radius**2
    r_mean = float(np.mean(radius))
    passive = car == "passive"
    if passive:
        engine, box = p.powertrain.engine, p.powertrain.gearbox
        w_tab = np.asarray(engine.omega_table, float)
        t_tab = np.asarray(engine.torque_table, float)
        idle, limiter = float(engine.omega_idle), float(engine.omega_limiter)
        w_max, c_eb = float(engine.omega_max), float(engine.brake_coefficient)
        ratio = np.asarray(box.ratios, float) * float(box.final_drive)
        shift_time, hyst = float(box.shift_time), float(box.hysteresis)
        down_ok = limiter * (1.0 - float(box.downshift_margin))
        m_eff = [
            m
            + float(np.sum(wheel_mass / e))
            + gi * gr * gr / r_mean**2  # the gear inertia on the wheels
            for e, gi, gr in zip(
                np.asarray(box.efficiency, float),
                np.asarray(box.inertia, float),
                ratio,
                strict=True,
            )
        ]
        gear, timer = 0, 0.0
    else:
        # Each wheel at full pedal: min(T_peak, P_peak / omega) / R with omega = v / R.
        f_peak = np.asarray(p.powertrain.peak_torque, float) / radius
        p_peak = np.asarray(p.powertrain.peak_power, float)
        m_eff = m + float(np.sum(wheel_mass))

    dt = AGENT_DT / SUBSTEPS
    v = s = time = 0.0
    while True:
        d = float(np.interp(s % length, s_grid, free, period=length))
        target = min(V_MAX, math.sqrt(2.0 * DECEL * max(d - MARGIN, 0.0)) + 5.0)
        pedal = min(max(K_V * (target - v), -MAX_BRAKE), 1.0)
        for _ in range(SUBSTEPS):
            if passive:
                omega = v / r_mean
                w_gear = omega * ratio  # [rad/s] the engine's speed in each gear
                full = np.interp(np.maximum(w_gear, idle), w_tab, t_tab) * ratio
                full = np.where(w_gear > limiter, 0.0, full)
                best = max(
                    (g for g in range(ratio.size) if w_gear[g] < down_ok),
                    key=lambda g: full[g],
                    default=gear,
                )
                if best != gear and full[best] > full[gear] * (1 + hyst) and timer <= 0:
                    gear, timer = best, shift_time
                else:
                    timer = max(timer - dt, 0.0)
                w_e = max(omega * ratio[gear], idle)
                k = c_eb * (w_e - idle) / (w_max - idle)
                t_e = float(np.interp(w_e, w_tab, t_tab)) * (
                    max(pedal, 0.0) * (1 + k) - k
                )
                t_e = 0.0 if (w_e > limiter or timer > 0.0) else t_e
                drive = t_e * ratio[gear] / r_mean
                mass = m_eff[gear]
            else:
                wheels = np.minimum(f_peak, p_peak / max(v, 1e-9))
                drive = max(pedal, 0.0) * float(np.sum(wheels))
                mass = m_eff
            moving = v > 1e-3
            resist = drag * v * v + moving * crr * (m * G + downforce * v * v)
            brake = moving * max(-pedal, 0.0) * brake_force
            v_new = max(v + (drive - brake - resist) / mass * dt, 0.0)
            s_new = s + 0.5 * (v + v_new) * dt
            time += dt
            if s_new >= FINISH:
                return time - dt * (s_new - FINISH) / (s_new - s)
            v, s = v_new, s_new


@functools.cache
def simulated_lap(car: str):
    env = make_env(car, "brondehach")
    telemetry, metrics, alive = jax.jit(lambda k: baselines.drive_episode(env, k))(
        jax.random.PRNGKey(0)
    )
    return jax.tree_util.tree_map(np.asarray, (telemetry, metrics, alive))


@pytest.mark.parametrize("car", ["active", "passive"])
def test_scripted_driver_finishes_a_lap_of_brondehach(car):
    telemetry, metrics, alive = simulated_lap(car)
    last = int(np.nonzero(alive)[0][-1])
    # The paper's episode: 3900 m from a standing start; the driver keeps to the road.
    assert float(metrics["term_finish"][last]) == 1.0
    assert float(telemetry["episode_distance"][last]) >= 3900.0
    assert np.all(np.isnan(telemetry["lap_time"][:last]))
    assert np.max(np.abs(telemetry["track_pos"][alive])) < 1.0
    lap, model = float(telemetry["lap_time"][last]), predicted_lap(car)
    assert model * (1.0 - BELOW) < lap < model * (1.0 + ABOVE), (lap, model)


def test_scripted_driver_gap_between_the_cars():
    laps = {}
    for car in ("active", "passive"):
        telemetry, _, alive = simulated_lap(car)
        laps[car] = float(telemetry["lap_time"][int(np.nonzero(alive)[0][-1])])
    gap = laps["passive"] - laps["active"]
    model_gap = predicted_lap("passive") - predicted_lap("active")
    assert model_gap > 0.0  # the model itself orders them
    assert abs(gap - model_gap) < GAP_TOL, (gap, model_gap)
