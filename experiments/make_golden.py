"""Golden outputs of the physics, for tests/test_golden.py (issue 11: faster physics).

Writes ``tests/data/golden_dynamics.npz``:

* ``{car}/in/...`` and ``{car}/out/...``: :func:`a4wd_jax.dynamics.step` (the function
  the env's substep loop calls) with its real inputs, a state, the clipped controls and
  the surface under each wheel, from ``N`` random valid states per car, vmapped and
  jitted in float32 as the env runs it. The states cover 0..90 m/s forward (some
  standing, some reversing slowly), sideways sliding, yaw rates up to 3 rad/s, free
  rolling, locked, braking, spinning and reversed wheels, every steering angle, the
  previous step's accelerations, every (friction, rolling resistance) pair of
  brondehach's road, borders and sides (friction 0 included) per wheel, and for the
  passive car every gear, shifts under way and engine speeds;
* ``{car}/traj64/...``: a float64 trajectory (under ``jax.enable_x64``) of
  :data:`TRAJ_STEPS` substeps from ``{car}/traj_start/...`` under
  ``{car}/traj_controls`` (:func:`trajectory_controls`: full drive, steering, braking
  to lock, a drive/brake split) on ``{car}/traj_surface/...``, the left wheels on a
  lower-friction border.

Info entries equal to a state field bit for bit (``vx``, ``wheel_omega``, ...) are
stored once, as the state's.

``meta/commit`` records the git commit the file was made at (and whether the physics
files had uncommitted changes). Reproducible: fixed seeds, no input from outside.

Run: ``python experiments/make_golden.py``; ``--check`` recomputes everything with
today's code and prints the largest relative differences against the committed file
instead of writing it.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "data" / "golden_dynamics.npz"
N = 10_000
TRAJ_STEPS = 400
CARS = ("active", "passive")
PHYSICS_FILES = ("a4wd_jax/dynamics.py", "a4wd_jax/tire.py", "a4wd_jax/powertrain.py")

# (friction, rolling resistance) of every surface brondehach's loader gives a wheel:
# road, borders, sides (tests/test_golden.py checks that the list is complete).
SURFACES = np.array(
    [
        (1.1, 0.01),  # road, first: half the cars have it under every wheel
        (0.0, 0.001),
        (0.6, 0.15),
        (0.6, 0.3),
        (0.8, 0.015),
        (1.1, 0.002),
        (1.2, 0.05),
    ]
)


def git_commit() -> str:
    """HEAD's hash, with ``+dirty`` if a physics file differs from it."""
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--", *PHYSICS_FILES],
        cwd=ROOT,
        capture_output=True,
        text=True,
    ).stdout.strip()
    return head + ("+dirty" if dirty else "")


def random_inputs(name: str, n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` random valid (state, controls, surface) of car ``name``, as float64."""
    from a4wd_jax import cars

    params = cars.make(name)
    rng = np.random.default_rng(seed)
    R = np.asarray(params.wheel_radius, np.float64)
    u = lambda lo, hi, shape=(n,): rng.uniform(lo, hi, shape)  # noqa: E731

    # Speed: mostly 0..90 m/s forward, 5 % standing still, 5 % slowly backwards.
    kind = rng.choice(3, size=n, p=[0.9, 0.05, 0.05])
    vx = np.select([kind == 0, kind == 1], [u(0.0, 90.0), 0.0], u(-3.0, 0.0))
    # Sideways: small slip angles mostly, some pure sliding at low speed.
    vy = np.where(rng.random(n) < 0.8, u(-0.15, 0.15) * vx, u(-8.0, 8.0))
    yaw_rate = np.where(rng.random(n) < 0.8, u(-1.0, 1.0), u(-3.0, 3.0))
    # Wheels: free rolling, +-slip, locked, spinning, reversed.
    roll = (vx[:, None] + 0.8 * yaw_rate[:, None]) / R
    wheel_kind = rng.choice(5, size=(n, 4), p=[0.35, 0.3, 0.15, 0.12, 0.08])
    omega = np.select(
        [wheel_kind == 0, wheel_kind == 1, wheel_kind == 2, wheel_kind == 3],
        [
            roll,
            roll * (1.0 + u(-0.3, 0.3, (n, 4))),
            0.0,
            roll * (1.0 + u(0.3, 1.5, (n, 4))) + u(0.0, 60.0, (n, 4)),
        ],
        u(-20.0, 0.0, (n, 4)),
    )
    steer_lock = float(params.steer_lock)
    steer = (
        np.where(rng.random(n) < 0.1, rng.choice([-1.0, 1.0], n), u(-1.0, 1.0))
        * steer_lock
    )
    # Positions half near the origin (so the position increments are checked to the
    # tolerance), half across a 1 km track.
    near = rng.random(n) < 0.5
    scale = np.where(near, 1.0, 1000.0)
    inputs = {
        "x": u(-1.0, 1.0) * scale,
        "y": u(-1.0, 1.0) * scale,
        "yaw": u(-np.pi, np.pi),
        "vx": vx,
        "vy": vy,
        "yaw_rate": yaw_rate,
        "wheel_omega": omega,
        "steer": steer,
        "ax": u(-30.0, 15.0),
        "ay": u(-25.0, 25.0),
    }
    n_act = 2 if name == "passive" else 5
    controls = u(-1.0, 1.0, (n, n_act))
    # Exact extremes and zeros, where the max/min and brake thresholds sit.
    extreme = rng.random((n, n_act)) < 0.3
    controls = np.where(extreme, rng.choice([-1.0, 0.0, 1.0], (n, n_act)), controls)
    inputs["controls"] = controls
    pick = rng.integers(0, len(SURFACES), (n, 4))
    on_road = rng.random((n, 1)) < 0.5
    pick = np.where(on_road, 0, pick)
    inputs["friction"] = SURFACES[pick, 0]
    inputs["rolling_resistance"] = SURFACES[pick, 1]
    if name == "passive":
        # Mostly the gear that suits the speed (as driving gives), else any gear.
        train = params.powertrain
        G = np.asarray(train.gearbox.ratios * train.gearbox.final_drive)
        limiter = float(train.engine.omega_limiter)
        omega_e = np.abs(np.mean(omega, axis=1, keepdims=True)) * G
        suits = np.argmax(np.where(omega_e < limiter, G, -1.0), axis=1)
        gears = rng.integers(0, len(G), n)
        gear = np.where(rng.random(n) < 0.7, np.maximum(suits, 0), gears)
        inputs["gear"] = gear.astype(np.int32)
        shift_time = float(params.powertrain.gearbox.shift_time)
        inputs["shift_timer"] = np.where(rng.random(n) < 0.7, 0.0, u(0.0, shift_time))
        inputs["engine_omega"] = u(80.0, 900.0)
    return inputs


def vehicle_state(params, fields, dtype):
    """The VehicleState of the golden file's ``fields`` (the names of
    :func:`flatten_step_output` without ``state.``), batched or not: the one decoder
    of the file, used by this script and by tests/test_golden.py."""
    import jax.numpy as jnp

    from a4wd_jax import dynamics
    from a4wd_jax import powertrain as pt

    f = lambda k: jnp.asarray(fields[k], dtype)  # noqa: E731
    if dynamics.is_passive(params):
        drive = pt.GearboxState(
            gear=jnp.asarray(fields["gear"], jnp.int32),
            shift_timer=f("shift_timer"),
            engine_omega=f("engine_omega"),
        )
    else:
        drive = pt.MotorState()
    return dynamics.VehicleState(
        x=f("x"),
        y=f("y"),
        yaw=f("yaw"),
        vx=f("vx"),
        vy=f("vy"),
        yaw_rate=f("yaw_rate"),
        wheel_omega=f("wheel_omega"),
        steer=f("steer"),
        ax=f("ax"),
        ay=f("ay"),
        powertrain=drive,
    )


def to_state(params, inputs, dtype):
    """The VehicleState, controls and Surface of ``inputs`` (batched)."""
    import jax.numpy as jnp

    from a4wd_jax import dynamics

    f = lambda k: jnp.asarray(inputs[k], dtype)  # noqa: E731
    surface = dynamics.Surface(
        friction=f("friction"), rolling_resistance=f("rolling_resistance")
    )
    return vehicle_state(params, inputs, dtype), f("controls"), surface


def flatten_step_output(new_state, info) -> dict[str, np.ndarray]:
    """The new state's fields (``state.<name>``) and the info (``info.<name>``)."""
    out = {}
    for fld in dataclasses.fields(new_state):
        value = getattr(new_state, fld.name)
        if fld.name == "powertrain":
            for sub in dataclasses.fields(value):
                out[f"state.{sub.name}"] = np.asarray(getattr(value, sub.name))
        else:
            out[f"state.{fld.name}"] = np.asarray(value)
    for key, value in info.items():
        out[f"info.{key}"] = np.asarray(value)
    return out


def step_outputs(name: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One float32 :func:`dynamics.step` of every input, vmapped and jitted."""
    import jax
    import jax.numpy as jnp

    from a4wd_jax import cars, dynamics

    params = cars.make(name)
    state, controls, surface = to_state(params, inputs, jnp.float32)
    step = jax.jit(jax.vmap(dynamics.step, in_axes=(None, 0, 0, 0)))
    return flatten_step_output(*step(params, state, controls, surface))


def trajectory_controls(name: str) -> np.ndarray:
    """[TRAJ_STEPS, action_size] a scripted manoeuvre (2 ms per row).

    0-100 full drive from rest; 100-160 full drive, steering ramping left; 160-240 full
    brake (wheels lock), steer right; 240-300 coast with a steering sine; 300-340
    (active) drive front / brake rear, (passive) half throttle; 340-400 full drive.
    """
    t = np.arange(TRAJ_STEPS)
    steer = np.select(
        [t < 100, t < 160, t < 240, t < 300],
        [0.0, (t - 100) / 60.0, -0.5, np.sin((t - 240) / 10.0)],
        0.2,
    )
    pedal = np.select([t < 160, t < 240, t < 300, t < 340], [1.0, -1.0, 0.0, 0.5], 1.0)
    if name == "passive":
        return np.stack([steer, pedal], axis=1)
    torques = np.repeat(pedal[:, None], 4, axis=1)
    split = (t >= 300) & (t < 340)
    torques[split] = [1.0, 1.0, -0.3, -0.3]
    return np.concatenate([steer[:, None], torques], axis=1)


def trajectory_start(name: str):
    """The trajectory's start (free rolling; 12 m/s, passive 25 m/s) and surface."""
    import jax.numpy as jnp

    from a4wd_jax import cars, dynamics

    params = cars.make(name)
    if dynamics.is_passive(params):
        # Near the limiter in first gear: it shifts up at once, and down braking.
        state = dynamics.init_state(params, x=3.0, y=-2.0, yaw=0.3, speed=25.0)
        state = state.replace(powertrain=state.powertrain.replace(gear=jnp.int32(0)))
    else:
        state = dynamics.init_state(params, x=3.0, y=-2.0, yaw=0.3, speed=12.0)
    surface = dynamics.Surface(
        friction=jnp.array([0.8, 1.1, 0.8, 1.1]),
        rolling_resistance=jnp.array([0.015, 0.01, 0.015, 0.01]),
    )
    return state, surface


def trajectory(name: str, state, controls, surface) -> dict[str, np.ndarray]:
    """Float64 states and infos of every substep (call under ``jax.enable_x64``)."""
    import jax

    from a4wd_jax import cars, dynamics

    params = cars.make(name)

    def body(s, c):
        s, info = dynamics.step(params, s, c, surface)
        return s, (s, info)

    _, (states, infos) = jax.jit(lambda s, c: jax.lax.scan(body, s, c))(state, controls)
    return flatten_step_output(states, infos)


def dedupe(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Drops ``.../info.k`` where it equals ``.../state.k`` bit for bit."""
    out = {}
    for key, value in arrays.items():
        twin = key.replace("/info.", "/state.")
        if twin != key and twin in arrays and np.array_equal(arrays[twin], value):
            continue
        out[key] = value
    return out


def compute() -> dict[str, np.ndarray]:
    """Everything the golden file holds, computed with today's code."""
    import jax
    import jax.numpy as jnp

    arrays = {}
    for i, name in enumerate(CARS):
        inputs = random_inputs(name, N, seed=11 + i)
        for key, value in inputs.items():
            dtype = np.int32 if key == "gear" else np.float32
            arrays[f"{name}/in/{key}"] = value.astype(dtype)
        # The step sees the float32 inputs exactly as stored.
        stored = {k[len(f"{name}/in/") :]: v for k, v in arrays.items() if "/in/" in k}
        stored = {k: v for k, v in stored.items() if k in inputs}
        for key, value in step_outputs(name, stored).items():
            arrays[f"{name}/out/{key}"] = value
        with jax.enable_x64(True):
            state, surface = trajectory_start(name)
            controls = jnp.asarray(trajectory_controls(name), jnp.float64)
            arrays[f"{name}/traj_controls"] = np.asarray(controls)
            for key, value in flatten_step_output(state, {}).items():
                arrays[f"{name}/traj_start/{key}"] = value
            arrays[f"{name}/traj_surface/friction"] = np.asarray(surface.friction)
            arrays[f"{name}/traj_surface/rolling_resistance"] = np.asarray(
                surface.rolling_resistance
            )
            for key, value in trajectory(name, state, controls, surface).items():
                arrays[f"{name}/traj64/{key}"] = value
    return dedupe(arrays)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, do not write")
    args = parser.parse_args()
    arrays = compute()
    if args.check:
        with np.load(OUT) as f:
            print(f"golden made at {f['meta/commit']}, today {git_commit()}")
            for key in sorted(arrays):
                a, b = np.asarray(arrays[key], np.float64), f[key].astype(np.float64)
                err = np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30), initial=0)
                if err > 0:
                    print(f"{key:40s} max rel diff {err:.3g}")
        return
    arrays["meta/commit"] = np.array(git_commit())
    OUT.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(OUT, **arrays)
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e6:.2f} MB) at {arrays['meta/commit']}")


if __name__ == "__main__":
    main()
