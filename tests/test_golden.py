"""Golden outputs of the physics (issue 11): a faster physics must compute the same.

``tests/data/golden_dynamics.npz`` is made by ``experiments/make_golden.py`` at the
commit it records (``meta/commit``), before the physics was optimised:

* one float32 :func:`dynamics.step` (what the env's substep loop calls, with a state,
  the controls and the surface under each wheel) from 10,000 random valid states of
  each car matches within 1e-5 relative;
* a float64 trajectory of each car (400 substeps: drive, steer, braking to lock, gear
  shifts) matches within 1e-9 relative.

Absolute floor (float32 step): 1e-5 times the mean magnitude of the quantity over the
10,000 samples. Forces, moments, accelerations and slips near 0 come out of sums and
differences of terms of the quantity's typical size (four tyre forces, ``omega R -
v``, the rotation of ``(vx, vy)``), and float32 rounds those relative to the terms,
not to the small result; a relative test alone would demand more digits than float32
has there. Positions have a floor of 1e-5 m (half the samples are within 1 m of the
origin, so their 2 ms increments are checked), and yaw is compared modulo 2 pi (a
wrap at +-pi may fall on either side). The float64 trajectory's floor is 1e-9 times
the quantity's largest magnitude along it, for the same reason.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import cars, dynamics

GOLDEN = Path(__file__).parent / "data" / "golden_dynamics.npz"
CARS = ("active", "passive")


@pytest.fixture(scope="module")
def golden():
    with np.load(GOLDEN) as f:
        return dict(f)


def _get(arrays, prefix):
    n = len(prefix)
    return {k[n:]: v for k, v in arrays.items() if k.startswith(prefix)}


def _make_golden():
    """experiments/make_golden.py, the owner of the golden file's format."""
    path = Path(__file__).resolve().parents[1] / "experiments" / "make_golden.py"
    spec = importlib.util.spec_from_file_location("make_golden", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


FORMAT = _make_golden()
_state = FORMAT.vehicle_state
_flatten = FORMAT.flatten_step_output


def _compare(got, want, rtol, floor, pos_floor):
    """Names of the entries outside ``rtol |want| + atol``, with their worst error."""
    assert set(got) >= set(want), sorted(set(want) - set(got))
    bad = []
    for key, ref in want.items():
        ref = ref.astype(np.float64)
        # An info entry equal to a state field is stored once, as the state's.
        twin = key.replace("state.", "info.")
        names = [key] + ([twin] if twin in got and twin not in want else [])
        for name in names:
            value = got[name].astype(np.float64)
            err = np.abs(value - ref)
            if key == "state.yaw":
                err = np.abs((value - ref + np.pi) % (2 * np.pi) - np.pi)
            atol = pos_floor if key in ("state.x", "state.y") else floor(ref)
            excess = err - (rtol * np.abs(ref) + atol)
            if np.any(excess > 0) or not np.all(np.isfinite(value)):
                i = np.unravel_index(np.argmax(excess), excess.shape)
                bad.append(f"{name}: at {i} got {value[i]!r}, want {ref[i]!r}")
    return bad


def test_golden_file_records_its_commit(golden):
    commit = str(golden["meta/commit"])
    assert len(commit) >= 40 and not commit.endswith("+dirty"), commit


@pytest.mark.parametrize("name", CARS)
def test_one_step_from_random_states_matches_golden(golden, name):
    params = cars.make(name)
    inputs = _get(golden, f"{name}/in/")
    assert inputs["vx"].shape == (10_000,)
    state = _state(params, inputs, jnp.float32)
    surface = dynamics.Surface(
        friction=jnp.asarray(inputs["friction"]),
        rolling_resistance=jnp.asarray(inputs["rolling_resistance"]),
    )
    step = jax.jit(jax.vmap(dynamics.step, in_axes=(None, 0, 0, 0)))
    got = _flatten(*step(params, state, jnp.asarray(inputs["controls"]), surface))
    want = _get(golden, f"{name}/out/")
    floor = lambda ref: 1e-5 * np.mean(np.abs(ref))  # noqa: E731
    bad = _compare(got, want, rtol=1e-5, floor=floor, pos_floor=1e-5)
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("name", CARS)
def test_float64_trajectory_matches_golden(golden, name):
    with jax.enable_x64(True):
        params = cars.make(name)
        state = _state(params, _get(golden, f"{name}/traj_start/state."), jnp.float64)
        surface = dynamics.Surface(
            **{
                k: jnp.asarray(v)
                for k, v in _get(golden, f"{name}/traj_surface/").items()
            }
        )
        controls = jnp.asarray(golden[f"{name}/traj_controls"])
        assert controls.dtype == jnp.float64 and controls.shape[0] == 400

        def body(s, c):
            s, info = dynamics.step(params, s, c, surface)
            return s, (s, info)

        _, (states, infos) = jax.jit(lambda s, c: jax.lax.scan(body, s, c))(
            state, controls
        )
        got = _flatten(states, infos)
    assert got["state.vx"].dtype == np.float64
    want = _get(golden, f"{name}/traj64/")
    floor = lambda ref: 1e-9 * np.max(np.abs(ref))  # noqa: E731
    bad = _compare(got, want, rtol=1e-9, floor=floor, pos_floor=1e-9)
    assert not bad, "\n".join(bad)


def test_golden_states_cover_every_surface_of_brondehach(golden):
    from a4wd_jax import track as trk

    track = trk.load("brondehach")
    pairs = set()
    for kind in ("border_left", "border_right", "side_left", "side_right", "road"):
        friction = np.asarray(getattr(track, f"friction_{kind}"), np.float32)
        rolling = np.asarray(getattr(track, f"rolling_{kind}"), np.float32)
        pairs |= set(zip(friction.tolist(), rolling.tolist(), strict=True))
    for name in CARS:
        seen = set(
            zip(
                golden[f"{name}/in/friction"].ravel().tolist(),
                golden[f"{name}/in/rolling_resistance"].ravel().tolist(),
                strict=True,
            )
        )
        assert pairs <= seen, pairs - seen
