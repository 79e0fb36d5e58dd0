"""A TORCS car file (``cars/<car>/<car>.xml``) as the figures `cars.make` builds on.

`read_car` returns a dict with the keys of `a4wd_jax.cars.CAR7`, in SI units the way
TORCS's ``GfParmGetNum`` converts them (engine speeds stay in rpm, as in ``CAR7``).
Per-axle figures are read from the left wheel, brake and wing of each axle. The final
drive is the ratio of the differential the engine drives first (``Drivetrain/type``:
the rear one for RWD, the front one for FWD, the central one for 4WD: TORCS_PHYSICS
§6), and the limited-slip figures are the rear differential's (our passive 4WD uses
them front and rear). A figure the file does not give is taken from ``fallback``
when one is passed, and reported; otherwise the file is refused, naming what is
missing.

    figures, filled = car_torcs.read_car("pw-206wrc.xml", fallback=cars.CAR7)
    params = cars.make("passive", figures=figures)
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

# GfParm unit names -> factor to SI (rpm kept: the figures hold engine speeds in rpm).
UNITS = {
    None: 1.0,
    "": 1.0,
    "m": 1.0,
    "mm": 1e-3,
    "cm": 1e-2,
    "in": 0.0254,
    "ft": 0.3048,
    "kg": 1.0,
    "lbs": 0.45359237,
    "kg.m2": 1.0,
    "N.m": 1.0,
    "s": 1.0,
    "l": 1.0,
    "m2": 1.0,
    "cm2": 1e-4,
    "deg": math.pi / 180.0,
    "rad": 1.0,
    "deg/s": math.pi / 180.0,
    "rad/s": 1.0,
    "kPa": 1e3,
    "Pa": 1.0,
    "rpm": 1.0,
    "%": 0.01,
}

# key -> (section path, attribute) of the figures that are one number.
SCALARS = {
    "mass": (("Car",), "mass"),
    "gc_height": (("Car",), "GC height"),
    "front_rear_weight": (("Car",), "front-rear weight repartition"),
    "mass_repartition": (("Car",), "mass repartition coefficient"),
    "body_length": (("Car",), "body length"),
    "body_width": (("Car",), "body width"),
    "front_axle_x": (("Front Axle",), "xpos"),
    "rear_axle_x": (("Rear Axle",), "xpos"),
    "roll_center_height": (("Front Axle",), "roll center height"),
    "stiffness": (("Front Left Wheel",), "stiffness"),
    "dynamic_friction": (("Front Left Wheel",), "dynamic friction"),
    "mu": (("Front Left Wheel",), "mu"),
    "cx": (("Aerodynamics",), "Cx"),
    "front_area": (("Aerodynamics",), "front area"),
    "steer_lock": (("Steer",), "steer lock"),
    "steer_speed": (("Steer",), "max steer speed"),
    "brake_repartition": (("Brake System",), "front-rear brake repartition"),
    "brake_pressure": (("Brake System",), "max pressure"),
    "tickover_rpm": (("Engine",), "tickover"),
    "limiter_rpm": (("Engine",), "revs limiter"),
    "revs_max_rpm": (("Engine",), "revs maxi"),
    "shift_time": (("Gearbox",), "shift time"),
    "lsd_slip_bias": (("Rear Differential",), "max slip bias"),
    "lsd_locking_torque": (("Rear Differential",), "locking input torque"),
    "lsd_locking_brake_torque": (("Rear Differential",), "locking brake input torque"),
}
# key -> (section of the front axle's, of the rear axle's, attribute): (front, rear).
PAIRS = {
    "axle_inertia": ("Front Axle", "Rear Axle", "inertia"),
    "wheel_y": ("Front Left Wheel", "Rear Left Wheel", "ypos"),
    "rim_diameter": ("Front Left Wheel", "Rear Left Wheel", "rim diameter"),
    "tire_width": ("Front Left Wheel", "Rear Left Wheel", "tire width"),
    "tire_aspect": ("Front Left Wheel", "Rear Left Wheel", "tire height-width ratio"),
    "wheel_inertia": ("Front Left Wheel", "Rear Left Wheel", "inertia"),
    "ride_height": ("Front Left Wheel", "Rear Left Wheel", "ride height"),
    "camber": ("Front Left Wheel", "Rear Left Wheel", "camber"),
    "clift": ("Aerodynamics", "Aerodynamics", ("front Clift", "rear Clift")),
    "wing_area": ("Front Wing", "Rear Wing", "area"),
    "wing_angle": ("Front Wing", "Rear Wing", "angle"),
    "disk_diameter": ("Front Left Brake", "Rear Left Brake", "disk diameter"),
    "piston_area": ("Front Left Brake", "Rear Left Brake", "piston area"),
    "pad_mu": ("Front Left Brake", "Rear Left Brake", "mu"),
    "brake_inertia": ("Front Left Brake", "Rear Left Brake", "inertia"),
}
FINAL_DRIVE = {"RWD": "Rear Differential", "FWD": "Front Differential"}
FINAL_DRIVE["4WD"] = "Central Differential"


class CarFileError(ValueError):
    """A TORCS car file that cannot be read as figures; the message names the cause."""


def _section(root: ET.Element, path: tuple[str, ...]) -> ET.Element | None:
    node = root
    for name in path:
        node = node.find(f"section[@name='{name}']") if node is not None else None
    return node


def _number(node: ET.Element | None, attr: str, where: str) -> float | None:
    """The attribute ``attr`` of section ``node`` in SI units; None where absent."""
    att = node.find(f"attnum[@name='{attr}']") if node is not None else None
    if att is None:
        return None
    unit, text = att.get("unit"), att.get("val")
    if unit not in UNITS:
        raise CarFileError(f"{where}: unknown unit {unit!r} of {attr!r}")
    try:
        value = float(text) * UNITS[unit]
    except (TypeError, ValueError):
        raise CarFileError(f"{where}: {attr!r} = {text!r} is no number") from None
    if not math.isfinite(value):
        raise CarFileError(f"{where}: {attr!r} = {text!r} is not finite")
    return value


def _engine_table(root, where):
    points = _section(root, ("Engine", "data points"))
    if points is None:
        return None, None
    rows = []
    for p in points.findall("section"):
        rows.append((_number(p, "rpm", where), _number(p, "Tq", where)))
    if not rows or any(r is None or t is None for r, t in rows):
        raise CarFileError(f"{where}: Engine/data points need rpm and Tq in each point")
    return tuple(r for r, _ in rows), tuple(t for _, t in rows)


def _gears(root, where):
    gears = _section(root, ("Gearbox", "gears"))
    if gears is None:
        return None
    out, k = [], 1
    while (g := gears.find(f"section[@name='{k}']")) is not None:
        row = [_number(g, a, where) for a in ("ratio", "inertia", "efficiency")]
        if None in row:
            raise CarFileError(f"{where}: Gearbox/gears/{k} lacks ratio/inertia/eff.")
        out.append(row)
        k += 1
    if not out:
        raise CarFileError(f"{where}: Gearbox/gears has no gear 1")
    return tuple(tuple(r[i] for r in out) for i in range(3))


def _read_xml(path: Path) -> ET.Element:
    if not path.is_file():
        raise CarFileError(f"{path}: no such file")
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as err:
        raise CarFileError(f"{path}: malformed or truncated XML ({err})") from None


def read_car(path: str | Path, fallback: dict | None = None) -> tuple[dict, list]:
    """The figures of a TORCS car file (see the module docstring).

    Args:
      path: the car's XML file.
      fallback: figures (`cars.CAR7`'s keys) for what the file does not give.

    Returns:
      (figures with every key of `cars.CAR7`, the keys taken from ``fallback``).

    Raises:
      CarFileError: a missing or malformed file, an unknown unit, a non-number, or
        (without ``fallback``) a figure the file does not give.
    """
    path = Path(path)
    where = str(path)
    root = _read_xml(path)
    out: dict = {}
    for key, (sec, attr) in SCALARS.items():
        out[key] = _number(_section(root, sec), attr, where)
    for key, (front, rear, attr) in PAIRS.items():
        fa, ra = attr if isinstance(attr, tuple) else (attr, attr)
        pair = (
            _number(_section(root, (front,)), fa, where),
            _number(_section(root, (rear,)), ra, where),
        )
        out[key] = None if None in pair else pair
    if out["wheel_y"] is not None:  # the left wheels' ypos, as distances
        out["wheel_y"] = tuple(abs(y) for y in out["wheel_y"])
    out["engine_rpm"], out["engine_torque"] = _engine_table(root, where)
    gears = _gears(root, where)
    names = ("gear_ratios", "gear_inertia", "gear_efficiency")
    out.update(
        dict.fromkeys(names) if gears is None else dict(zip(names, gears, strict=True))
    )
    drive = _section(root, ("Drivetrain",))
    kind = drive.find("attstr[@name='type']") if drive is not None else None
    kind = kind.get("val") if kind is not None else "RWD"
    if kind not in FINAL_DRIVE:
        raise CarFileError(f"{where}: Drivetrain/type {kind!r} (want RWD, FWD, 4WD)")
    out["final_drive"] = _number(_section(root, (FINAL_DRIVE[kind],)), "ratio", where)
    missing = sorted(k for k, v in out.items() if v is None)
    if missing and fallback is None:
        raise CarFileError(f"{where}: the file gives no {missing}")
    for key in missing:
        out[key] = fallback[key]
    return out, missing
