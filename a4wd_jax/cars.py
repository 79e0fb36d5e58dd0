"""The study's cars, built from TORCS's car7-trb1 figures, and the car kinds.

:data:`CAR7` holds the figures of TORCS 1.3.7's ``cars/car7-trb1/car7-trb1.xml``
(units converted to SI the way TORCS's ``GfParmGetNum`` does); every derived figure is
computed below from them, following TORCS simuv2 (``shared/design/TORCS_PHYSICS.md``)
and SPEC §3. ``tests/test_cars.py`` checks :data:`CAR7` against the XML file.
:func:`active_4wd` (four wheel motors) and :func:`passive_4wd` (car7's engine and
gearbox, our 4WD conversion) give the parameters. The car kinds (:data:`KINDS`,
:func:`kind`, :class:`CarKind`: ``"active"``, ``"passive"`` and ``"fixed_split"``, SPEC
§7's powertrain ablation, an action map on the active car by
:func:`fixed_split_controls`) name what an agent drives; :func:`make` and
:func:`controls` give a kind's parameters and controls, :func:`build` a whole `Car`.

Details (figures, mass, the three kinds): docs/physics.md, "Model and sources" and
"Three car kinds: active, passive and the fixed split".
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax import powertrain as pt
from a4wd_jax.dynamics import G, Surface, VehicleParams, is_passive
from a4wd_jax.tire import TireParams, shape_coefficients

_RPM = 2.0 * math.pi / 60.0  # rad/s per rpm
_INCH = 0.0254  # m

# Figures of car7-trb1.xml (TORCS 1.3.7), SI units; wheel tuples are (front, rear).
CAR7 = {
    "mass": 1150.0,  # [kg] Car/mass (with driver, no fuel)
    "gc_height": 0.22,  # [m] Car/GC height
    "front_rear_weight": 0.495,  # [-] Car/front-rear weight repartition
    "mass_repartition": 0.5,  # [-] Car/mass repartition coefficient
    "body_length": 4.39,  # [m] Car/body length
    "body_width": 1.94,  # [m] Car/body width
    "front_axle_x": 1.16,  # [m] Front Axle/xpos
    "rear_axle_x": -1.44,  # [m] Rear Axle/xpos
    "axle_inertia": (0.0056, 0.0080),  # [kg m^2] Front/Rear Axle/inertia
    "roll_center_height": 0.09,  # [m] Front/Rear Axle/roll center height
    "wheel_y": (0.84, 0.80),  # [m] |ypos| of the Front/Rear wheels
    "rim_diameter": (18.0 * _INCH, 18.0 * _INCH),  # [m] rim diameter (18 in)
    "tire_width": (0.255, 0.330),  # [m] tire width
    "tire_aspect": (0.40, 0.30),  # [-] tire height-width ratio
    "wheel_inertia": (1.22, 1.22),  # [kg m^2] wheel inertia
    "ride_height": (0.080, 0.100),  # [m] ride height
    "camber": (math.radians(-4.0), math.radians(-2.5)),  # [rad] camber
    "stiffness": 27.0,  # [-] tyre stiffness (magic-formula B C)
    "dynamic_friction": 0.80,  # [-] dynamic friction 80 %
    "mu": 1.6,  # [-] tyre mu
    "cx": 0.34,  # [-] Aerodynamics/Cx
    "front_area": 1.89,  # [m^2] Aerodynamics/front area
    "clift": (0.7, 0.7),  # [kg/m] Aerodynamics/front, rear Clift
    "wing_area": (0.4, 0.72),  # [m^2] Front/Rear Wing/area
    "wing_angle": (math.radians(1.0), math.radians(9.0)),  # [rad] wing angles
    "steer_lock": math.radians(21.0),  # [rad] Steer/steer lock
    "steer_speed": math.radians(360.0),  # [rad/s] Steer/max steer speed
    "brake_repartition": 0.54,  # [-] Brake System/front-rear brake repartition
    "brake_pressure": 30000e3,  # [Pa] Brake System/max pressure (30000 kPa)
    "disk_diameter": (0.380, 0.330),  # [m] Brake/disk diameter
    "piston_area": (50e-4, 25e-4),  # [m^2] Brake/piston area (50, 25 cm^2)
    "pad_mu": (0.38, 0.38),  # [-] Brake/mu
    "brake_inertia": (0.1241, 0.0714),  # [kg m^2] Brake/inertia
    "engine_rpm": (0, 1000, 2000, 3000, 4000, 5000, 6000, 7000, 8000, 9000, 10000),
    "engine_torque": (
        91.0,
        287.0,
        377.0,
        455.0,
        492.0,
        517.0,
        501.0,
        492.0,
        453.0,
        333.98,
        185.10,
    ),  # [N m] Engine/data points
    "tickover_rpm": 2000.0,  # Engine/tickover
    "limiter_rpm": 8500.0,  # Engine/revs limiter
    "revs_max_rpm": 10000.0,  # Engine/revs maxi
    "gear_ratios": (3.5, 2.6, 1.9, 1.54, 1.25, 1.05),  # Gearbox/gears/1..6/ratio
    "gear_inertia": (0.003, 0.0037, 0.0048, 0.0064, 0.0107, 0.0150),  # [kg m^2]
    "gear_efficiency": (0.955, 0.957, 0.950, 0.983, 0.948, 0.940),  # [-]
    "shift_time": 0.15,  # [s] Gearbox/shift time
    "final_drive": 3.25,  # [-] Rear Differential/ratio
    "lsd_slip_bias": 0.03,  # [-] Rear Differential/max slip bias
    "lsd_locking_torque": 5000.0,  # [N m] Rear Differential/locking input torque
    "lsd_locking_brake_torque": 1500.0,  # [N m] .../locking brake input torque
}

# TORCS defaults and constants used with the figures (TORCS_PHYSICS.md).
ELASTICITY = 0.7  # [-] tyre E, TORCS default "elasticity factor"
LOAD_FACTOR_MIN, LOAD_FACTOR_MAX = 0.8, 1.6  # [-] TORCS load-sensitivity bounds
OPERATING_LOAD_FACTOR = 1.2  # [-] TORCS default operating load / static load
ENGINE_BRAKE_COEFFICIENT = 0.33  # [-] TORCS default "brake coefficient"
AIR_HALF_DENSITY = 0.645  # [kg/m^3] TORCS's SCx2 = 0.645 Cx A (rho / 2, rho 1.29)
# pw-206wrc.xml, Central Differential: min / max torque bias 40 % / 60 %; TORCS's
# default viscosity factor 1.0.
CENTRAL_BIAS = (0.40, 0.60)
CENTRAL_VISCOSITY = 1.0  # [s/rad]
# brondehach's road surface "rroad" (friction 1.1, rolling resistance 0.01, from the
# track file): the default ground under the wheels.
ROAD_FRICTION, ROAD_ROLLING_RESISTANCE = 1.1, 0.01
# [m/s] slip regularisation: keeps the low-speed lateral and yaw modes stable with
# explicit body integration at 2 ms (time constant ~0.8 ms per m/s of this speed).
SLIP_SPEED = 3.0
GEAR_HYSTERESIS = 0.03  # [-] wheel-torque gain needed before the gearbox shifts
DOWNSHIFT_MARGIN = 0.04  # [-] a downshift must land 4 % below the rev limiter


def _axles(pair) -> np.ndarray:
    """(front, rear) -> per wheel (FL, FR, RL, RR)."""
    return np.repeat(np.asarray(pair, dtype=float), 2)


def geometry(car: dict = CAR7) -> dict:
    """Derived chassis figures (TORCS ``SimCarConfig``, ``SimWheelConfig``)."""
    m, g_fr = car["mass"], car["front_rear_weight"]
    # CG: x_cg = g_fr x_f + (1 - g_fr) x_r; distances to the axles a, b.
    x_cg = g_fr * car["front_axle_x"] + (1.0 - g_fr) * car["rear_axle_x"]
    a = car["front_axle_x"] - x_cg  # 1.313 m
    b = x_cg - car["rear_axle_x"]  # 1.287 m
    # Yaw inertia, box formula: I_z = m (W^2 + k^2 l^2) / 12 = 822 kg m^2.
    yaw_inertia = (
        m
        * (car["body_width"] ** 2 + (car["mass_repartition"] * car["body_length"]) ** 2)
    ) / 12.0
    # Static loads: W_front = m g g_fr (left/right split 0.5), W_rear = m g (1 - g_fr).
    static = _axles((m * G * g_fr / 2.0, m * G * (1.0 - g_fr) / 2.0))
    # Wheel radius R = rim / 2 + width * aspect: 0.3306 m front, 0.3276 m rear.
    radius = _axles(
        [
            d / 2.0 + w * r
            for d, w, r in zip(
                car["rim_diameter"], car["tire_width"], car["tire_aspect"], strict=True
            )
        ]
    )
    # Rotating inertia: wheel + brake disc + half the axle (TORCS SimWheelConfig).
    inertia = _axles(
        [
            iw + ib + ia / 2.0
            for iw, ib, ia in zip(
                car["wheel_inertia"],
                car["brake_inertia"],
                car["axle_inertia"],
                strict=True,
            )
        ]
    )
    y_f, y_r = car["wheel_y"]
    return {
        "a": a,
        "b": b,
        "yaw_inertia": yaw_inertia,
        "static_load": static,
        "wheel_x": np.array([a, a, -b, -b]),
        "wheel_y": np.array([y_f, -y_f, y_r, -y_r]),
        "wheel_radius": radius,
        "wheel_inertia": inertia,
    }


def aerodynamics(car: dict = CAR7) -> dict:
    """Drag and downforce coefficients (TORCS ``aero.cpp``, ``wing.cpp``).

    Body drag ``SCx2 = 0.645 Cx A``; a wing of area S at angle t gives drag
    ``1.23 S sin t`` and downforce ``4.92 S sin t`` times vx^2; body lift per axle is
    ``Clift g_e vx^2`` with the ground effect ``g_e = 2 exp(-3 h^4)`` of the static
    ride heights (``h = 1.5 * sum of the 4 ride heights``). Each wing is counted on its
    own axle (SPEC §3's per-axle figures); TORCS applies it at the wing's x, which would
    move ~0.1 N s^2/m^2 of the rear wing's share further rearwards.
    """
    scx2 = AIR_HALF_DENSITY * car["cx"] * car["front_area"]
    wing_drag = [
        1.23 * s * math.sin(t)
        for s, t in zip(car["wing_area"], car["wing_angle"], strict=True)
    ]
    wing_down = [4.0 * d for d in wing_drag]
    h_sum = 1.5 * 2.0 * sum(car["ride_height"])
    ground_effect = 2.0 * math.exp(-3.0 * h_sum**4)
    body_lift = [c * ground_effect for c in car["clift"]]
    return {
        "scx2": scx2,
        "drag": scx2 + sum(wing_drag),
        "downforce": np.array(body_lift) + np.array(wing_down),
        "ground_effect": ground_effect,
    }


def brake_torques(car: dict = CAR7) -> np.ndarray:
    """Maximum brake torque per wheel (TORCS ``brake.cpp``): 5848 / 2163 N m.

    ``T = (d / 2) A_piston mu_pad p_max rep``, ``rep`` = 0.54 front, 0.46 rear.
    """
    rep = car["brake_repartition"]
    shares = (rep, 1.0 - rep)
    return _axles(
        [
            d / 2.0 * area * mu * car["brake_pressure"] * share
            for d, area, mu, share in zip(
                car["disk_diameter"],
                car["piston_area"],
                car["pad_mu"],
                shares,
                strict=True,
            )
        ]
    )


def engine_peaks(car: dict = CAR7) -> dict:
    """Peak torque and peak power of the torque table, with where they occur.

    The power ``T(w) w`` is piecewise quadratic between table points; its maximum over
    idle <= w < limiter (TORCS's rule) is found on a fine grid: 379.5 kW at 8000 rpm.
    """
    rpm = np.asarray(car["engine_rpm"], dtype=float)
    tq = np.asarray(car["engine_torque"], dtype=float)
    grid = np.linspace(car["tickover_rpm"], car["limiter_rpm"], 65001)[:-1]
    power = np.interp(grid, rpm, tq) * grid * _RPM
    i_t = int(np.argmax(tq))
    i_p = int(np.argmax(power))
    return {
        "peak_torque": float(tq[i_t]),
        "peak_torque_rpm": float(rpm[i_t]),
        "peak_power": float(power[i_p]),
        "peak_power_rpm": float(grid[i_p]),
    }


def _tire(car: dict, static_load: np.ndarray, skid_factor: float) -> TireParams:
    B, C = shape_coefficients(car["stiffness"], car["dynamic_friction"])
    camber = _axles(car["camber"])
    return TireParams(
        B=jnp.asarray(B),
        C=jnp.asarray(C),
        E=jnp.asarray(ELASTICITY),
        mu=jnp.asarray(np.full(4, car["mu"])),
        lf_min=jnp.asarray(LOAD_FACTOR_MIN),
        lf_max=jnp.asarray(LOAD_FACTOR_MAX),
        op_load=jnp.asarray(OPERATING_LOAD_FACTOR * static_load),
        # TORCS: 1 + 0.05 sin(-18 camber) with camber in radians (same sign both sides).
        camber_factor=jnp.asarray(1.0 + 0.05 * np.sin(-18.0 * camber)),
        skid_factor=jnp.asarray(skid_factor),
        max_slip=jnp.asarray(1.5),
    )


def _chassis(car: dict, powertrain, skid_factor: float) -> VehicleParams:
    geo = geometry(car)
    aero = aerodynamics(car)
    y_f, y_r = car["wheel_y"]
    # Equal springs, no anti-roll bars: roll stiffness ~ track^2, front share
    # 1.68^2 / (1.68^2 + 1.60^2) = 0.524.
    roll_share_front = (2 * y_f) ** 2 / ((2 * y_f) ** 2 + (2 * y_r) ** 2)
    f = jnp.asarray
    return VehicleParams(
        mass=f(car["mass"]),
        yaw_inertia=f(geo["yaw_inertia"]),
        wheel_x=f(geo["wheel_x"]),
        wheel_y=f(geo["wheel_y"]),
        wheel_radius=f(geo["wheel_radius"]),
        wheel_inertia=f(geo["wheel_inertia"]),
        static_load=f(geo["static_load"]),
        # TORCS's pitch lever: CG height + ride height (mean), ~0.31 m.
        pitch_lever=f(car["gc_height"] + float(np.mean(car["ride_height"]))),
        # TORCS's roll lever: the roll-centre height, 0.09 m.
        roll_lever=f(car["roll_center_height"]),
        roll_share_front=f(roll_share_front),
        drag_coefficient=f(aero["drag"]),
        downforce=f(aero["downforce"]),
        steer_lock=f(car["steer_lock"]),
        steer_rate=f(car["steer_speed"]),
        ackermann=f(1.0),
        brake_torque=f(brake_torques(car)),
        slip_speed=f(SLIP_SPEED),
        tire=_tire(car, geo["static_load"], skid_factor),
        powertrain=powertrain,
        road=Surface(
            friction=f(np.full(4, ROAD_FRICTION)),
            rolling_resistance=f(np.full(4, ROAD_ROLLING_RESISTANCE)),
        ),
    )


def active_4wd(skid_factor: float = 0.0, car: dict = CAR7) -> VehicleParams:
    """The active 4WD car: four wheel motors, steering + four torque actions.

    Each motor: peak power = engine peak / 4 (94.9 kW), peak torque = first-gear wheel
    torque / 4 (517 N m * 3.5 * 3.25 / 4 = 1470 N m), constant torque up to the base
    speed P / T (64.5 rad/s, 21 m/s), constant power above. No motor inertia is added
    to the wheels.

    Args:
      skid_factor: TORCS k_skid (0 = "pro", the default; 0.3 = "semi-pro").
      car: the figures (default car7-trb1).
    """
    peaks = engine_peaks(car)
    first_gear = car["gear_ratios"][0] * car["final_drive"]
    motors = pt.WheelMotors(
        peak_torque=jnp.full(4, peaks["peak_torque"] * first_gear / 4.0),
        peak_power=jnp.full(4, peaks["peak_power"] / 4.0),
    )
    return _chassis(car, motors, skid_factor)


def passive_4wd(skid_factor: float = 0.0, car: dict = CAR7) -> VehicleParams:
    """The passive 4WD car: car7-trb1's engine and gearbox, steering + one pedal.

    Args:
      skid_factor: TORCS k_skid (0 = "pro", the default; 0.3 = "semi-pro").
      car: the figures (default car7-trb1).
    """
    f = jnp.asarray
    engine = pt.Engine(
        omega_table=f(np.asarray(car["engine_rpm"], dtype=float) * _RPM),
        torque_table=f(np.asarray(car["engine_torque"], dtype=float)),
        omega_idle=f(car["tickover_rpm"] * _RPM),
        omega_limiter=f(car["limiter_rpm"] * _RPM),
        omega_max=f(car["revs_max_rpm"] * _RPM),
        brake_coefficient=f(ENGINE_BRAKE_COEFFICIENT),
    )
    gearbox = pt.Gearbox(
        ratios=f(np.asarray(car["gear_ratios"])),
        final_drive=f(car["final_drive"]),
        inertia=f(np.asarray(car["gear_inertia"])),
        efficiency=f(np.asarray(car["gear_efficiency"])),
        shift_time=f(car["shift_time"]),
        hysteresis=f(GEAR_HYSTERESIS),
        downshift_margin=f(DOWNSHIFT_MARGIN),
    )
    diffs = pt.Differentials(
        central_min_bias=f(CENTRAL_BIAS[0]),
        central_max_bias=f(CENTRAL_BIAS[1]),
        central_viscosity=f(CENTRAL_VISCOSITY),
        slip_bias=f(np.full(2, car["lsd_slip_bias"])),
        locking_torque=f(np.full(2, car["lsd_locking_torque"])),
        locking_brake_torque=f(np.full(2, car["lsd_locking_brake_torque"])),
    )
    train = pt.EngineDrivetrain(engine=engine, gearbox=gearbox, differentials=diffs)
    return _chassis(car, train, skid_factor)


@dataclasses.dataclass(frozen=True)
class CarKind:
    """A car as an agent sees it: its action and the physics that action drives."""

    name: str  # "active" | "passive" | "fixed_split"
    physics: str  # the parameters it drives: "active" (motors) | "passive" (engine)
    action_names: tuple[str, ...]  # the action's components, in order
    label: str  # for figures and logs, e.g. "fixed-split 4WD"

    @property
    def action_size(self) -> int:
        return len(self.action_names)

    @property
    def engine(self) -> bool:
        """Driven through an engine and gearbox (else four wheel motors)."""
        return self.physics == "passive"

    @property
    def per_wheel(self) -> bool:
        """The action sets each wheel's torque (else one pedal for all four)."""
        return self.action_size == 5


_KINDS = {
    "active": CarKind(
        "active", "active", ("steer", "FL", "FR", "RL", "RR"), "active 4WD"
    ),
    "passive": CarKind("passive", "passive", ("steer", "pedal"), "passive 4WD"),
    "fixed_split": CarKind(
        "fixed_split", "active", ("steer", "pedal"), "fixed-split 4WD"
    ),
}
KINDS: tuple[str, ...] = tuple(_KINDS)  # ("active", "passive", "fixed_split")


def kind(name: str) -> CarKind:
    """The car kind called ``name``; ValueError naming the valid kinds otherwise."""
    if not isinstance(name, str) or name not in _KINDS:
        raise ValueError(f"unknown car {name!r}: expected one of {list(KINDS)}")
    return _KINDS[name]


def fixed_split_controls(action: jax.Array) -> jax.Array:
    """The fixed-split car's action map: (steer, pedal) -> the active car's controls.

    Args:
      action: [..., 2] steer, pedal.

    Returns:
      [..., 5] steer, then the pedal on each wheel FL, FR, RL, RR (+1 full motor
      torque, -1 full brake: the brakes' own front/rear ratio).
    """
    action = jnp.asarray(action)
    pedal = action[..., 1:2]
    return jnp.concatenate([action[..., :1], pedal, pedal, pedal, pedal], axis=-1)


def controls(name: str, action: jax.Array) -> jax.Array:
    """The physics controls (:func:`a4wd_jax.dynamics.step`) of car ``name``'s action.

    The identity for the active and the passive car, :func:`fixed_split_controls`
    for the fixed split.

    Args:
      name: the car kind.
      action: [..., A] the kind's action (A = ``kind(name).action_size``).

    Raises:
      ValueError: an unknown kind, or an action whose last axis is not A.
    """
    car = kind(name)
    action = jnp.asarray(action)
    if action.shape[-1:] != (car.action_size,):
        raise ValueError(
            f"the {name} car takes {car.action_size} action components "
            f"{car.action_names}, got shape {action.shape}"
        )
    if car.per_wheel or car.engine:  # the physics takes the action as it is
        return action
    return fixed_split_controls(action)  # one pedal on the four motors


def check_params(name: str, params: VehicleParams) -> None:
    """ValueError unless ``params`` are the physics car ``name`` drives."""
    want = kind(name).physics
    have = "passive" if is_passive(params) else "active"
    if want != have:
        raise ValueError(
            f"car {name!r} drives the {want} car's parameters, got the {have} car's"
        )


def make(
    name: str, skid_factor: float = 0.0, figures: dict | None = None
) -> VehicleParams:
    """The parameters of car kind ``name`` (one of :data:`KINDS`).

    ``"fixed_split"`` gives the active car's parameters: it is an action map on
    them (:func:`controls`), not another car.

    Args:
      name: the car kind.
      skid_factor: TORCS's skid factor in [0, 1].
      figures: the TORCS-style figures (:data:`CAR7`'s keys; default :data:`CAR7`),
        e.g. :func:`a4wd_jax.car_torcs.read_car` of another TORCS car file.

    Raises:
      ValueError: an unknown kind (the message lists the valid ones), a skid factor
        outside [0, 1] or figures without one of :data:`CAR7`'s keys.
    """
    builders = {"active": active_4wd, "passive": passive_4wd}
    physics = kind(name).physics
    if not (isinstance(skid_factor, int | float) and 0.0 <= skid_factor <= 1.0):
        raise ValueError(f"skid_factor must be a number in [0, 1], got {skid_factor!r}")
    figures = CAR7 if figures is None else figures
    missing = sorted(set(CAR7) - set(figures))
    if missing:
        raise ValueError(f"car figures lack {missing} (every key of cars.CAR7)")
    return builders[physics](skid_factor=float(skid_factor), car=figures)


@dataclasses.dataclass(frozen=True)
class Car:
    """A car as one value: its kind (action map) and its physics parameters.

    Built once (:func:`build`) and passed down: to the env (`a4wd_jax.env.make_env`),
    the envelopes and the QSS lap (`a4wd_jax.envelopes`, `a4wd_jax.qss`), the
    classical controller (`a4wd_jax.baselines`) and, through the env, the trainer,
    so no layer rebuilds it from a name.
    """

    kind: CarKind
    params: VehicleParams
    skid_factor: float = 0.0
    figures: str = "car7-trb1"  # where the figures came from (a label)

    @property
    def name(self) -> str:
        return self.kind.name

    @property
    def action_names(self) -> tuple[str, ...]:
        return self.kind.action_names

    @property
    def action_size(self) -> int:
        return self.kind.action_size


def build(
    name: str | Car,
    skid_factor: float = 0.0,
    figures: dict | None = None,
    source: str = "car7-trb1",
) -> Car:
    """Car kind ``name`` as a `Car` (a `Car` is returned as it is).

    Args:
      name: a car kind (:data:`KINDS`) or a `Car`.
      skid_factor, figures: as for :func:`make`. source: a label of the figures.
    """
    if isinstance(name, Car):
        return name
    params = make(name, skid_factor, figures)
    source = source if figures is not None else "car7-trb1"
    return Car(kind(name), params, float(skid_factor), source)


def name_and_params(car: str | Car, params=None) -> tuple[str, VehicleParams]:
    """(kind name, parameters) of a car given as a `Car`, or as a name with optional
    parameters (built with :func:`make` when not given)."""
    if isinstance(car, Car):
        return car.name, car.params
    return car, make(car) if params is None else params
