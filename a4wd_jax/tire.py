"""TORCS-style combined-slip magic-formula tyre.

Equations from TORCS simuv2 1.3.7 ``wheel.cpp`` (``SimWheelConfig``,
``SimWheelUpdateForce``), summarised in ``shared/design/TORCS_PHYSICS.md`` §4, and
Pacejka's "Tire and Vehicle Dynamics" (magic formula, ch. 4):

* shape ``f(s) = sin(C atan(B s (1 - E) + E atan(B s))) (1 + k_skid s)`` of the
  combined slip ``s = min(sqrt(kappa^2 + sigma_y^2), s_max)``;
* load-sensitive friction
  ``mu_eff = mu (lf_min + (lf_max - lf_min) exp(lf_K F_z / F_op))``;
* force magnitude ``F = f(s) F_z mu_eff k_surface k_camber``, split along the slip
  direction (an isotropic friction circle).

Sign conventions (SPEC §4.2): ``kappa = (omega R - v_t) / |v_t|`` is positive when
driving and gives a positive (forward) longitudinal force; ``sigma_y = sin(alpha)``
with ``alpha`` positive when the wheel's velocity points left of its heading gives a
negative (rightward) lateral force.

All functions work element-wise, so the four wheels (trailing axis of 4, order FL, FR,
RL, RR) are one call. In float32, ``atan`` and ``sin`` of the shape are polynomials
(:func:`atan_f32`, :func:`sin_f32`, within 1.5 ulp) that XLA vectorises and fuses.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax.pytree import pytree_dataclass

# Below this combined slip the force direction is undefined; the tiny offset keeps
# kappa / s finite (F(s) / s -> B C F_max as s -> 0) and its gradient finite at s = 0.
_SLIP_EPS2 = 1e-12

# float32 atan and sin for the tyre curve as polynomials XLA vectorises and fuses
# (its CPU atan and sin are scalar library calls: most of a physics step's time).
# Coefficients: least squares on Chebyshev nodes in float64 of (atan(x) / x - 1) / z on
# z = x^2 in [0, 1], and of the sine and cosine series remainders on [0, (pi/4)^2].
# Worst error against the correctly rounded value, measured on every float32 of each
# binade from 2^-8 up (sampled below): atan 1.37 ulp (all reals), sin 1.43 ulp
# (|x| <= 5 pi / 4; the tyre's argument is C atan(.) <= C pi / 2, C < 2); see
# tests/test_tire_fastmath.py.
_ATAN_COEFFS = (
    -0.333333331144683,
    0.19999954628481048,
    -0.1428414166180275,
    0.1108964598080828,
    -0.08938815907844887,
    0.07051794125386182,
    -0.049293450278652735,
    0.02663056842581714,
    -0.009316565525884404,
    0.0015265718517347218,
)
_SIN_COEFFS = (
    -0.16666666664146224,
    0.0083333319128926,
    -0.0001984009920260898,
    2.7251086123088967e-06,
)
_COS_COEFFS = (
    -0.4999999999994051,
    0.041666666632349414,
    -0.0013888884797232347,
    2.4799798661717318e-05,
    -2.7232566138062075e-07,
)
_PI_HI = np.float32(math.pi)
_PI_LO = np.float32(math.pi - float(_PI_HI))
_HALF_PI_HI = np.float32(math.pi / 2)
_HALF_PI_LO = np.float32(math.pi / 2 - float(_HALF_PI_HI))


def _horner(z: jax.Array, coeffs: tuple[float, ...]) -> jax.Array:
    p = jnp.asarray(coeffs[-1], z.dtype)
    for c in coeffs[-2::-1]:
        p = p * z + c
    return p


def _lo(value: np.float32) -> jax.Array:
    # XLA's simplifier folds (hi - a) + lo into (hi + lo) - a, which rounds lo away.
    return jax.lax.optimization_barrier(jnp.float32(value))


@jax.custom_jvp
def atan_f32(x: jax.Array) -> jax.Array:
    """``arctan`` of float32 ``x`` within 1.4 ulp, vectorisable (derivative exact)."""
    a = jnp.abs(x)
    big = a > 1.0
    w = jnp.where(big, 1.0 / jnp.where(big, a, 1.0), a)  # in [0, 1]
    z = w * w
    r = w + w * (z * _horner(z, _ATAN_COEFFS))
    r = jnp.where(big, (_HALF_PI_HI - r) + _lo(_HALF_PI_LO), r)
    return jnp.where(x < 0.0, -r, r)


@atan_f32.defjvp
def _atan_f32_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return atan_f32(x), dx / (1.0 + x * x)


def _sin_cos_f32(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    # Octant reduction of |x| <= 5 pi / 4 to |w| <= pi / 4 around 0, pi / 2 or pi;
    # each subtraction is exact (Sterbenz) where its result is used.
    a = jnp.abs(x)
    near = a <= np.float32(math.pi / 4)
    far = a > np.float32(3 * math.pi / 4)
    w = jnp.where(far, (_PI_HI - a) + _lo(_PI_LO), a)  # sin(pi - a), -cos(pi - a)
    d = (_HALF_PI_HI - a) + _lo(_HALF_PI_LO)  # sin(a) = cos(d), cos(a) = sin(d)
    w = jnp.where(near | far, w, d)
    z = w * w
    sin_w = w + w * (z * _horner(z, _SIN_COEFFS))
    cos_w = 1.0 + z * _horner(z, _COS_COEFFS)
    mid = ~(near | far)
    sin_a = jnp.where(mid, cos_w, sin_w)
    cos_a = jnp.where(mid, sin_w, jnp.where(far, -cos_w, cos_w))
    return jnp.where(x < 0.0, -sin_a, sin_a), cos_a


@jax.custom_jvp
def sin_f32(x: jax.Array) -> jax.Array:
    """``sin`` of float32 ``|x| <= 5 pi / 4`` within 1.5 ulp, vectorisable."""
    return _sin_cos_f32(x)[0]


@sin_f32.defjvp
def _sin_f32_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sin_cos_f32(x)
    return s, c * dx


@jax.custom_jvp
def cos_f32(x: jax.Array) -> jax.Array:
    """``cos`` of float32 ``|x| <= 5 pi / 4`` within 1.5 ulp, vectorisable."""
    return _sin_cos_f32(x)[1]


@cos_f32.defjvp
def _cos_f32_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sin_cos_f32(x)
    return c, -s * dx


def fast_atan(x: jax.Array) -> jax.Array:
    """``arctan``: :func:`atan_f32` for float32, ``jnp.arctan`` otherwise."""
    return atan_f32(x) if x.dtype == jnp.float32 else jnp.arctan(x)


def fast_sin(x: jax.Array) -> jax.Array:
    """``sin`` of ``|x| <= 5 pi / 4``: :func:`sin_f32` for float32, else ``jnp.sin``."""
    return sin_f32(x) if x.dtype == jnp.float32 else jnp.sin(x)


def fast_cos(x: jax.Array) -> jax.Array:
    """``cos`` of ``|x| <= 5 pi / 4``: :func:`cos_f32` for float32, else ``jnp.cos``."""
    return cos_f32(x) if x.dtype == jnp.float32 else jnp.cos(x)


@pytree_dataclass
class TireParams:
    """Magic-formula tyre parameters; per-wheel fields have a trailing axis of 4."""

    B: jax.Array  # [-] stiffness factor, stiffness / C (TORCS: 27 / 1.4097 = 19.15)
    C: jax.Array  # [-] shape factor, 2 - (2/pi) asin(dynamic friction)
    E: jax.Array  # [-] curvature factor ("elasticity factor", TORCS default 0.7)
    mu: jax.Array  # [-] peak friction coefficient at the operating load, (4,)
    lf_min: jax.Array  # [-] load-sensitivity factor at infinite load
    lf_max: jax.Array  # [-] load-sensitivity factor at zero load
    op_load: jax.Array  # [N] operating load: mu_eff = mu there, (4,)
    camber_factor: jax.Array  # [-] TORCS 1 + 0.05 sin(-18 camber[rad]), (4,)
    skid_factor: jax.Array  # [-] k_skid: 0 = TORCS "pro", 0.3 = "semi-pro"
    max_slip: jax.Array  # [-] combined slip cap (TORCS: 1.5)


def shape_coefficients(
    stiffness: float, dynamic_friction: float
) -> tuple[float, float]:
    """TORCS's (B, C) from the car file's ``stiffness`` and ``dynamic friction``.

    ``C = 2 - (2 / pi) asin(R_f)`` makes the sliding value ``sin(C pi / 2)`` equal to
    ``R_f`` (the ratio of sliding to peak grip); ``B = stiffness / C`` makes the initial
    slope ``B C`` equal to ``stiffness``.

    Args:
      stiffness: [-] the car file's ``stiffness`` (initial slope B C).
      dynamic_friction: [-] sliding / peak grip, clamped to [0.1, 1] as TORCS does.

    Returns:
      (B, C).
    """
    r_f = min(max(dynamic_friction, 0.1), 1.0)
    C = 2.0 - (2.0 / math.pi) * math.asin(r_f)
    return stiffness / C, C


def shape(s: jax.Array, params: TireParams) -> jax.Array:
    """Dimensionless force ``f(s)`` of the combined slip ``s >= 0`` (capped)."""
    s = jnp.minimum(s, params.max_slip)
    Bs = params.B * s
    f = fast_sin(params.C * fast_atan(Bs * (1.0 - params.E) + params.E * fast_atan(Bs)))
    return f * (1.0 + params.skid_factor * s)


def friction_coefficient(F_z: jax.Array, params: TireParams) -> jax.Array:
    """Load-sensitive friction ``mu_eff(F_z)``: 1.6 mu at zero load, mu at op load."""
    lf_K = jnp.log((1.0 - params.lf_min) / (params.lf_max - params.lf_min))
    return params.mu * (
        params.lf_min
        + (params.lf_max - params.lf_min) * jnp.exp(lf_K * F_z / params.op_load)
    )


def force_magnitude(
    s: jax.Array, F_z: jax.Array, surface_friction: jax.Array, params: TireParams
) -> jax.Array:
    """Magnitude of the combined tyre force in N.

    Args:
      s: [..., 4] combined slip (>= 0).
      F_z: [..., 4] N, normal load (>= 0).
      surface_friction: [..., 4] friction factor of the surface under each wheel.
      params: tyre parameters.

    Returns:
      [..., 4] N, ``f(s) F_z mu_eff k_surface k_camber``.
    """
    return (
        shape(s, params)
        * F_z
        * friction_coefficient(F_z, params)
        * surface_friction
        * params.camber_factor
    )


def force_per_slip(
    kappa: jax.Array,
    sigma_y: jax.Array,
    F_z: jax.Array,
    surface_friction: jax.Array,
    params: TireParams,
) -> jax.Array:
    """``F(s) / s``: the secant stiffness of the combined force, in N per unit slip.

    The forces are ``F_t = P kappa`` and ``F_n = -P sigma_y`` (see
    :func:`combined_forces`); ``P`` is finite at zero slip (``B C F_max`` there) and is
    never below the tangent stiffness on the concave rising branch.

    Args:
      kappa: [..., 4] longitudinal slip, positive when driving.
      sigma_y: [..., 4] lateral slip ``sin(alpha)``.
      F_z: [..., 4] N, normal load (>= 0).
      surface_friction: [..., 4] friction factor of the surface.
      params: tyre parameters.

    Returns:
      [..., 4] N.
    """
    s = jnp.sqrt(kappa * kappa + sigma_y * sigma_y + _SLIP_EPS2)
    return force_magnitude(s, F_z, surface_friction, params) / s


def combined_forces(
    kappa: jax.Array,
    sigma_y: jax.Array,
    F_z: jax.Array,
    surface_friction: jax.Array,
    params: TireParams,
) -> tuple[jax.Array, jax.Array]:
    """Longitudinal and lateral tyre forces in the wheel frame.

    Args:
      kappa: [..., 4] longitudinal slip, positive when driving.
      sigma_y: [..., 4] lateral slip ``sin(alpha)``, positive when the wheel's
        velocity points left of its heading.
      F_z: [..., 4] N, normal load (>= 0).
      surface_friction: [..., 4] friction factor of the surface.
      params: tyre parameters.

    Returns:
      (F_t, F_n): [..., 4] N, force along the wheel heading (forward positive) and
      across it (left positive). ``sqrt(F_t^2 + F_n^2) = F(s)``: the force lies on the
      friction circle's slip direction and never outside it.
    """
    per_slip = force_per_slip(kappa, sigma_y, F_z, surface_friction, params)
    return per_slip * kappa, -per_slip * sigma_y
