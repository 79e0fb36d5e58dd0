"""Drive the cars through scripted manoeuvres and print what they did.

``python -m a4wd_jax.drive [--car active|passive|fixed_split|both|all]
[--skid-factor K]`` (``both``, the default: the active and the passive car; ``all``:
the three). The fixed-split car's manoeuvres give the active car's figures: they
command the same torque on every wheel, which is what its pedal does.

Three manoeuvres on a flat road (brondehach's road surface), 500 Hz physics:

* launch: full power from standstill for 12 s (0-100 km/h, 0-200 km/h, speed reached;
  the passive car's gear shifts);
* braking: full brakes from 200 km/h, no ABS (stopping distance, when the wheels lock);
* ramp steer: the steering ramps from straight to full left lock over 6 s while a speed
  controller holds 30 m/s (peak lateral acceleration, steering angle at the peak).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax import cars, dynamics

DT = dynamics.DT


def _first_time(mask: np.ndarray) -> float:
    idx = np.nonzero(mask)[0]
    return float(idx[0] * DT) if idx.size else float("nan")


def _pedal_controls(car: str, n: int, pedal: float) -> jax.Array:
    """[n, controls] straight ahead with every torque or the pedal at ``pedal``."""
    action = jnp.zeros((n, cars.kind(car).action_size)).at[:, 1:].set(pedal)
    return cars.controls(car, action)


def _car(params: dynamics.VehicleParams, car: str | None) -> str:
    name = car or ("passive" if dynamics.is_passive(params) else "active")
    cars.check_params(name, params)
    return name


def launch(
    params: dynamics.VehicleParams, seconds: float = 12.0, car: str | None = None
) -> dict:
    """Full power from standstill (``car``: the kind; default the params' own)."""
    n = int(round(seconds / DT))
    controls = _pedal_controls(_car(params, car), n, 1.0)
    _, info = jax.jit(dynamics.rollout)(params, dynamics.init_state(params), controls)
    vx = np.asarray(info["vx"])
    out = {
        "0-100 km/h [s]": _first_time(vx >= 100 / 3.6),
        "0-200 km/h [s]": _first_time(vx >= 200 / 3.6),
        f"speed after {seconds:g} s [km/h]": float(vx[-1] * 3.6),
        "peak ax [g]": float(np.max(np.asarray(info["ax"])) / dynamics.G),
    }
    if "gear" in info:
        gear = np.asarray(info["gear"])
        shifts = np.nonzero(np.diff(gear))[0]
        out["shifts at [s]"] = ", ".join(f"{(i + 1) * DT:.2f}" for i in shifts)
        out["max engine rpm"] = float(np.max(np.asarray(info["engine_rpm"])))
    return out


def braking(
    params: dynamics.VehicleParams, speed: float = 200 / 3.6, car: str | None = None
) -> dict:
    """Full brakes from ``speed``, no ABS."""
    n = int(round(8.0 / DT))
    controls = _pedal_controls(_car(params, car), n, -1.0)
    state = dynamics.init_state(params, speed=speed)
    final, info = jax.jit(dynamics.rollout)(params, state, controls)
    vx = np.asarray(info["vx"])
    locked = np.asarray(info["wheel_omega"]) == 0.0
    return {
        "200-0 km/h distance [m]": float(final.x),
        "200-0 km/h time [s]": _first_time(vx < 0.01),
        "front wheels locked after [s]": _first_time(locked[:, 0]),
        "rear wheels locked after [s]": _first_time(locked[:, 2]),
        "peak deceleration [g]": float(-np.min(np.asarray(info["ax"])) / dynamics.G),
    }


def ramp_steer(
    params: dynamics.VehicleParams, speed: float = 30.0, car: str | None = None
) -> dict:
    """Steering ramp to full lock over 6 s at a held speed."""
    n = int(round(6.0 / DT))
    car = _car(params, car)
    size = cars.kind(car).action_size

    def body(state, i):
        pedal = jnp.clip(0.5 * (speed - state.vx), -1.0, 1.0)
        action = jnp.concatenate([jnp.stack([i / n]), jnp.full(size - 1, pedal)])
        return dynamics.step(params, state, cars.controls(car, action))

    run = jax.jit(lambda s: jax.lax.scan(body, s, jnp.arange(n, dtype=jnp.float32)))
    _, info = run(dynamics.init_state(params, speed=speed))
    ay = np.asarray(info["ay"])
    i = int(np.argmax(ay))
    return {
        "peak ay at 30 m/s [g]": float(ay[i] / dynamics.G),
        "steer at peak [deg]": float(np.degrees(np.asarray(info["steer"])[i])),
        "yaw rate at peak [deg/s]": float(np.degrees(np.asarray(info["yaw_rate"])[i])),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m a4wd_jax.drive", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--car", choices=[*cars.KINDS, "both", "all"], default="both")
    parser.add_argument(
        "--skid-factor",
        type=float,
        default=0.0,
        help="TORCS tyre skid factor: 0 = 'pro' (default), 0.3 = 'semi-pro'",
    )
    args = parser.parse_args(argv)
    names = {"both": ["active", "passive"], "all": list(cars.KINDS)}.get(
        args.car, [args.car]
    )
    print(f"a4wd_jax scripted drive, physics at {1 / DT:.0f} Hz on {jax.devices()[0]}")
    for name in names:
        params = cars.make(name, skid_factor=args.skid_factor)
        t0 = time.perf_counter()
        results = {
            **launch(params, car=name),
            **braking(params, car=name),
            **ramp_steer(params, car=name),
        }
        label = cars.kind(name).label
        print(f"\n{label}  ({time.perf_counter() - t0:.1f} s incl. compilation)")
        for key, value in results.items():
            text = f"{value:.2f}" if isinstance(value, float) else value
            print(f"  {key:<32} {text}")


if __name__ == "__main__":
    main()
