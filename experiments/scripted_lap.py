"""A scripted lap of brondehach with each car, and the track map coloured by speed.

``python experiments/scripted_lap.py [--out docs]``: drives the scripted centre-line
driver (``a4wd_jax.baselines``: Stanley steering, a speed target from the forward
lidar, braking kept below wheel lock) over the paper's standing-start 3900 m with
each car of ``--cars`` (default the active and the passive car; the fixed split's lap
is the active car's, the driver giving every wheel the same torque), prints the lap
times, and writes
``scripted_lap_{car}.png`` (track map coloured by speed) and ``scripted_lap_{car}.npz``
(the telemetry, with the car's name).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from a4wd_jax import analysis, baselines, cars, make_env, plots


def scripted_lap(car: str, track: str = "brondehach", seed: int = 0) -> dict:
    """Telemetry (numpy, steps that count) and summary of one scripted episode."""
    env = make_env(car, track)
    run = jax.jit(lambda k: baselines.drive_episode(env, k))
    telemetry, metrics, alive = jax.device_get(run(jax.random.PRNGKey(seed)))
    alive = np.asarray(alive, bool)
    telemetry = {k: np.asarray(v)[alive] for k, v in telemetry.items()}
    reason = [k for k, v in metrics.items() if k.startswith("term_") and v[alive][-1]]
    return {
        "telemetry": telemetry,
        "lap_time": float(telemetry["lap_time"][-1]),
        "distance": float(telemetry["episode_distance"][-1]),
        "reason": reason[0] if reason else "time limit",
        "env": env,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", default="docs", help="folder for the PNG and NPZ files"
    )
    parser.add_argument("--track", default="brondehach")
    parser.add_argument(
        "--cars",
        default="active,passive",
        help=f"comma-separated, some of {','.join(cars.KINDS)}",
    )
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [c for c in args.cars.split(",") if c]
    for car in names:
        cars.kind(car)  # an unknown name fails before any lap
    for car in names:
        t0 = time.perf_counter()
        lap = scripted_lap(car, args.track)
        tel = lap["telemetry"]
        print(
            f"{car:>11}: {lap['reason']}, {lap['distance']:.0f} m in "
            f"{lap['lap_time']:.2f} s (top {tel['speed'].max() * 3.6:.0f} km/h, "
            f"max |track_pos| {np.abs(tel['track_pos']).max():.2f}; "
            f"{time.perf_counter() - t0:.1f} s wall incl. compile)"
        )
        plots.track_map(
            lap["env"].track,
            out / f"scripted_lap_{car}.png",
            values=tel["speed"] * 3.6,
            line_xy=(tel["x"], tel["y"]),
            label="speed [km/h]",
            title=f"scripted driver, {cars.kind(car).label}: {lap['lap_time']:.2f} s "
            f"for {lap['distance']:.0f} m",
        )
        analysis.save_telemetry(out / f"scripted_lap_{car}.npz", tel, car)


if __name__ == "__main__":
    main()
