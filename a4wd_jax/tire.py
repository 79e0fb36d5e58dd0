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
RL, RR) are one call.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from a4wd_jax.pytree import pytree_dataclass

# Below this combined slip the force direction is undefined; the tiny offset keeps
# kappa / s finite (F(s) / s -> B C F_max as s -> 0) and its gradient finite at s = 0.
_SLIP_EPS2 = 1e-12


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
    f = jnp.sin(
        params.C * jnp.arctan(Bs * (1.0 - params.E) + params.E * jnp.arctan(Bs))
    )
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
