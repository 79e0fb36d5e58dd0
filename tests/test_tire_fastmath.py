"""The float32 polynomial atan, sin and cos of a4wd_jax.tire (issue 11: within 2 ulp).

Errors are measured against numpy's float64 value, in units of the float32 ulp there.
Here on every float32 around each branch edge and on a stride through every binade
of the domain; ``experiments/fastmath_ulp.py`` checks every float32 (worst: atan 1.37,
sin 1.42, cos 1.43 ulp).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import cars, dynamics, tire


def _floats(lo: float, hi: float, stride: int = 1) -> np.ndarray:
    a, b = np.float32(lo).view(np.int32), np.float32(hi).view(np.int32)
    return np.arange(a, b, stride, dtype=np.int32).view(np.float32)


def _around(points, n=20_000) -> np.ndarray:
    out = []
    for p in points:
        bits = np.float32(p).view(np.int32)
        out.append(np.arange(bits - n, bits + n, dtype=np.int32).view(np.float32))
    return np.concatenate(out)


def _ulp_error(f, ref, x: np.ndarray) -> np.ndarray:
    x = np.concatenate([x, -x])
    got = np.asarray(jax.jit(f)(jnp.asarray(x))).astype(np.float64)
    want = ref(x.astype(np.float64))
    ulp = np.spacing(np.abs(want).astype(np.float32)).astype(np.float64)
    return np.abs(got - want) / ulp


CASES = {
    "atan": (tire.atan_f32, np.arctan, 2.0**25, [1.0, 2.0**-8, 0.5, 2.0]),
    "sin": (
        tire.sin_f32,
        np.sin,
        5 * math.pi / 4,
        [math.pi / 4, math.pi / 2, 3 * math.pi / 4, math.pi, 2.0],
    ),
    "cos": (
        tire.cos_f32,
        np.cos,
        5 * math.pi / 4,
        [math.pi / 4, math.pi / 2, 3 * math.pi / 4, math.pi, 2.0],
    ),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_within_2_ulp(name):
    f, ref, top, edges = CASES[name]
    x = np.concatenate(
        [
            _floats(1e-30, 2.0**-8, 10_007),
            _floats(2.0**-8, top, 101),
            _around([e for e in edges if e <= top]),
            np.float32([0.0, top]),
        ]
    )
    err = _ulp_error(f, ref, x)
    assert np.max(err) <= 2.0, (name, x[np.argmax(err) % x.size], np.max(err))
    # Almost everywhere within the half ulp of correct rounding or one ulp more.
    assert np.mean(err > 1.0) < 0.01


def test_signs_zero_and_large_arguments():
    x = jnp.float32([0.0, -0.0, 1e30, -1e30, np.inf, -np.inf])
    np.testing.assert_array_equal(
        tire.atan_f32(x),
        np.float32([0, 0, np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2]),
    )
    assert float(tire.sin_f32(jnp.float32(0.0))) == 0.0
    assert float(tire.cos_f32(jnp.float32(0.0))) == 1.0


def test_derivatives_are_the_exact_ones():
    x = jnp.linspace(-3.5, 3.5, 101, dtype=jnp.float32)
    d_atan = jax.vmap(jax.grad(tire.atan_f32))(x)
    d_sin = jax.vmap(jax.grad(tire.sin_f32))(x)
    d_cos = jax.vmap(jax.grad(tire.cos_f32))(x)
    np.testing.assert_allclose(d_atan, 1.0 / (1.0 + x * x), rtol=1e-6)
    np.testing.assert_allclose(d_sin, np.cos(np.float64(x)), rtol=2e-6, atol=1e-7)
    np.testing.assert_allclose(d_cos, -np.sin(np.float64(x)), rtol=2e-6, atol=1e-7)


def test_dispatch_keeps_float64_on_the_library_functions():
    with jax.enable_x64(True):
        x = jnp.linspace(-3.0, 3.0, 7, dtype=jnp.float64)
        for fast, exact in [
            (tire.fast_atan, jnp.arctan),
            (tire.fast_sin, jnp.sin),
            (tire.fast_cos, jnp.cos),
        ]:
            assert fast(x).dtype == jnp.float64
            np.testing.assert_array_equal(fast(x), exact(x))


@pytest.mark.parametrize("name", ["active", "passive"])
def test_float32_step_gradients_finite_at_standstill_lock_and_extremes(name):
    params = cars.make(name)
    n_act = dynamics.action_size(params)
    states = [
        dynamics.init_state(params, speed=0.0),  # standstill
        dynamics.init_state(params, speed=40.0).replace(
            wheel_omega=jnp.zeros(4, jnp.float32)  # all four locked
        ),
        dynamics.init_state(params, speed=90.0, yaw=3.14159).replace(
            vy=jnp.float32(-20.0), yaw_rate=jnp.float32(3.0), steer=jnp.float32(0.36)
        ),
    ]
    controls = [
        jnp.zeros(n_act, jnp.float32),
        -jnp.ones(n_act, jnp.float32),
        jnp.ones(n_act, jnp.float32),
    ]

    def speed_after(c, s):
        new, info = dynamics.step(params, s, c)
        return new.vx + new.vy + new.yaw_rate + jnp.sum(new.wheel_omega) + info["ax"]

    value_and_grad = jax.jit(jax.value_and_grad(speed_after))
    for s in states:
        for c in controls:
            value, grad = value_and_grad(c, s)
            assert np.isfinite(value) and np.all(np.isfinite(grad)), (s, c, grad)
