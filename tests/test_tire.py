"""Tyre: TORCS's magic formula, load sensitivity and the friction circle."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import cars, tire

PARAMS = cars.active_4wd().tire
F_Z = jnp.full(4, 3000.0)
ROAD = jnp.full(4, 1.1)


def test_shape_coefficients_from_car_file():
    # C = 2 - (2/pi) asin(0.8) = 2 - 0.63662 * 0.927295 = 1.409666; B = 27 / C.
    B, C = tire.shape_coefficients(27.0, 0.80)
    assert C == pytest.approx(1.409666, abs=1e-6)
    assert B == pytest.approx(19.153480, abs=1e-5)


@pytest.mark.parametrize(
    ("s", "expected"),
    [
        # s = 0.05: B s = 0.95767, atan = 0.76378, x = 0.3 * 0.95767 + 0.7 * 0.76378
        # = 0.82195, atan(x) = 0.68798, C * 0.68798 = 0.96982, sin = 0.824786.
        (0.05, 0.824786),
        # s = 0.195 (the peak): B s = 3.73493, x = 2.03691, atan(x) = 1.11442,
        # C * 1.11442 = 1.57096 ~ pi / 2, sin = 1.000000.
        (0.195, 1.000000),
        # s = 1.0 (locked wheel): B s = 19.15348, x = 6.80909, atan(x) = 1.42498,
        # C * 1.42498 = 2.00874, sin = 0.905626.
        (1.0, 0.905626),
    ],
)
def test_shape_golden_values(s, expected):
    assert float(tire.shape(jnp.asarray(s), PARAMS)) == pytest.approx(
        expected, abs=2e-6
    )


def test_golden_force_with_load_sensitivity_and_camber():
    # Front tyre, F_z = 3000 N on the road (friction 1.1):
    # mu_eff = 1.6 (0.8 + 0.8 exp(ln(0.25) 3000 / 3349.46)) = 1.649798;
    # camber factor 1 + 0.05 sin(-18 * -4 deg) = 1.047553;
    # F = 0.824786 * 3000 * 1.649798 * 1.1 * 1.047553 = 4703.94 N at s = 0.05.
    F = tire.force_magnitude(jnp.asarray(0.05), F_Z, ROAD, PARAMS)
    assert float(F[0]) == pytest.approx(4703.94, rel=1e-5)


def test_load_sensitivity_limits():
    op = PARAMS.op_load
    # TORCS: 1.6 mu at zero load, mu at the operating load.
    assert np.allclose(tire.friction_coefficient(jnp.zeros(4), PARAMS), 1.6 * 1.6)
    assert np.allclose(tire.friction_coefficient(op, PARAMS), 1.6, rtol=1e-6)
    # TORCS_PHYSICS.md §9: factor 1.052 at the static load, mu_eff = 1.683.
    static = cars.geometry()["static_load"]
    mu_static = tire.friction_coefficient(jnp.asarray(static), PARAMS)
    assert np.allclose(mu_static, 1.683, atol=5e-4)


def test_zero_force_at_zero_slip():
    F_t, F_n = tire.combined_forces(jnp.zeros(4), jnp.zeros(4), F_Z, ROAD, PARAMS)
    assert np.all(F_t == 0.0) and np.all(F_n == 0.0)


def test_odd_symmetry():
    kappa = jnp.array([0.01, 0.1, 0.3, 1.2])
    sigma = jnp.array([0.02, -0.05, 0.2, 0.7])
    F_t, F_n = tire.combined_forces(kappa, sigma, F_Z, ROAD, PARAMS)
    F_t2, F_n2 = tire.combined_forces(-kappa, -sigma, F_Z, ROAD, PARAMS)
    np.testing.assert_allclose(F_t2, -F_t, rtol=1e-6)
    np.testing.assert_allclose(F_n2, -F_n, rtol=1e-6)
    # Driving slip pushes forward; a wheel sliding left is pushed right.
    assert np.all(F_t > 0) and float(F_n[0]) < 0 and float(F_n[1]) > 0


def test_peak_near_mu_fz_friction():
    s = jnp.linspace(0.0, 1.5, 30001)
    F = jax.vmap(lambda x: tire.force_magnitude(x, F_Z, ROAD, PARAMS))(s)[:, 0]
    mu_eff = float(tire.friction_coefficient(F_Z, PARAMS)[0])
    camber = 1 + 0.05 * math.sin(-18 * math.radians(-4.0))
    peak = mu_eff * 3000.0 * 1.1 * camber
    i = int(np.argmax(F))
    assert float(F[i]) == pytest.approx(peak, rel=1e-4)
    # B C atan(...) reaches pi/2 near s = 0.195 (TORCS_PHYSICS.md §9).
    assert float(s[i]) == pytest.approx(0.195, abs=0.003)
    # Pro level (k_skid = 0): falls to 0.878 of the peak at the 1.5 slip cap.
    assert float(F[-1]) / peak == pytest.approx(0.8783, abs=5e-4)


def test_semi_pro_skid_factor_keeps_rising():
    semi = cars.active_4wd(skid_factor=0.3).tire
    s = jnp.linspace(0.0, 1.5, 1501)
    f = np.asarray(tire.shape(s, semi))
    # TORCS_PHYSICS.md §9: rises monotonically to 1.273 at s = 1.5.
    assert np.all(np.diff(f) > 0)
    assert f[-1] == pytest.approx(1.2735, abs=5e-4)


def test_combined_force_never_outside_friction_circle():
    key1, key2 = jax.random.split(jax.random.PRNGKey(0))
    kappa = jax.random.uniform(key1, (20000, 4), minval=-3.0, maxval=3.0)
    sigma = jax.random.uniform(key2, (20000, 4), minval=-1.0, maxval=1.0)
    F_t, F_n = tire.combined_forces(kappa, sigma, F_Z, ROAD, PARAMS)
    total = np.hypot(F_t, F_n)
    mu_eff = tire.friction_coefficient(F_Z, PARAMS)
    circle = np.asarray(mu_eff * F_Z * ROAD * PARAMS.camber_factor)
    assert np.all(total <= circle * (1 + 1e-5))
    # And the force lies along the slip direction: F_t / F_n = -kappa / sigma.
    np.testing.assert_allclose(F_t * sigma, -F_n * kappa, rtol=1e-4, atol=1e-2)


def test_gradient_finite_at_zero_slip():
    def total(k, s):
        F_t, F_n = tire.combined_forces(k, s, F_Z, ROAD, PARAMS)
        return jnp.sum(F_t + F_n)

    g = jax.grad(total, argnums=(0, 1))(jnp.zeros(4), jnp.zeros(4))
    assert all(np.all(np.isfinite(x)) for x in g)
