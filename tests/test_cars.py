"""The two cars' parameters: figures from car7-trb1.xml and what TORCS derives."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import baselines, car_torcs, cars, dynamics, envelopes, powertrain
from a4wd_jax import env as env_mod
from a4wd_jax import track as trk
from tests.conftest import shared_file

# GfParmGetNum's unit conversions for the units car7-trb1 uses.
_UNITS = {
    None: 1.0,
    "m": 1.0,
    "kg": 1.0,
    "kg.m2": 1.0,
    "N.m": 1.0,
    "s": 1.0,
    "l": 1.0,
    "in": 0.0254,
    "mm": 1e-3,
    "cm2": 1e-4,
    "m2": 1.0,
    "deg": math.pi / 180.0,
    "deg/s": math.pi / 180.0,
    "kPa": 1e3,
    "rpm": 1.0,  # kept in rpm in CAR7
    "%": 0.01,
}


def _read_car_xml():
    root = ET.parse(shared_file("torcs", "car7-trb1.xml")).getroot()

    def num(*path):
        node = root
        for name in path[:-1]:
            node = node.find(f"section[@name='{name}']")
        att = node.find(f"attnum[@name='{path[-1]}']")
        return float(att.get("val")) * _UNITS[att.get("unit")]

    return num, root


def test_car7_figures_match_the_torcs_file():
    num, root = _read_car_xml()
    c = cars.CAR7
    assert c["mass"] == num("Car", "mass")
    assert c["gc_height"] == num("Car", "GC height")
    assert c["front_rear_weight"] == num("Car", "front-rear weight repartition")
    assert c["mass_repartition"] == num("Car", "mass repartition coefficient")
    assert c["body_length"] == num("Car", "body length")
    assert c["body_width"] == num("Car", "body width")
    assert c["front_axle_x"] == num("Front Axle", "xpos")
    assert c["rear_axle_x"] == num("Rear Axle", "xpos")
    assert c["roll_center_height"] == num("Front Axle", "roll center height")
    for i, side in enumerate(("Front", "Rear")):
        wheel = f"{side} Left Wheel"
        assert c["wheel_y"][i] == pytest.approx(num(wheel, "ypos"))
        assert c["rim_diameter"][i] == pytest.approx(num(wheel, "rim diameter"))
        assert c["tire_width"][i] == pytest.approx(num(wheel, "tire width"))
        assert c["tire_aspect"][i] == num(wheel, "tire height-width ratio")
        assert c["wheel_inertia"][i] == num(wheel, "inertia")
        assert c["ride_height"][i] == pytest.approx(num(wheel, "ride height"))
        assert c["camber"][i] == pytest.approx(num(wheel, "camber"))
        assert c["stiffness"] == num(wheel, "stiffness")
        assert c["dynamic_friction"] == pytest.approx(num(wheel, "dynamic friction"))
        assert c["mu"] == num(wheel, "mu")
        brake = f"{side} Left Brake"
        assert c["disk_diameter"][i] == pytest.approx(num(brake, "disk diameter"))
        assert c["piston_area"][i] == pytest.approx(num(brake, "piston area"))
        assert c["pad_mu"][i] == num(brake, "mu")
        assert c["brake_inertia"][i] == num(brake, "inertia")
        assert c["axle_inertia"][i] == num(f"{side} Axle", "inertia")
        assert c["wing_area"][i] == num(f"{side} Wing", "area")
        assert c["wing_angle"][i] == pytest.approx(num(f"{side} Wing", "angle"))
        clift = "front Clift" if side == "Front" else "rear Clift"
        assert c["clift"][i] == num("Aerodynamics", clift)
    assert c["cx"] == num("Aerodynamics", "Cx")
    assert c["front_area"] == num("Aerodynamics", "front area")
    assert c["steer_lock"] == pytest.approx(num("Steer", "steer lock"))
    assert c["steer_speed"] == pytest.approx(num("Steer", "max steer speed"))
    assert c["brake_repartition"] == num("Brake System", "front-rear brake repartition")
    assert c["brake_pressure"] == pytest.approx(num("Brake System", "max pressure"))
    assert c["tickover_rpm"] == num("Engine", "tickover")
    assert c["limiter_rpm"] == num("Engine", "revs limiter")
    assert c["revs_max_rpm"] == num("Engine", "revs maxi")
    points = root.find("section[@name='Engine']/section[@name='data points']")
    table = [
        (
            float(p.find("attnum[@name='rpm']").get("val")),
            float(p.find("attnum[@name='Tq']").get("val")),
        )
        for p in points
    ]
    assert list(c["engine_rpm"]) == [r for r, _ in table]
    assert list(c["engine_torque"]) == [t for _, t in table]
    gears = root.find("section[@name='Gearbox']/section[@name='gears']")
    for k in range(6):
        g = gears.find(f"section[@name='{k + 1}']")
        assert c["gear_ratios"][k] == float(g.find("attnum[@name='ratio']").get("val"))
        assert c["gear_inertia"][k] == float(
            g.find("attnum[@name='inertia']").get("val")
        )
        eff = float(g.find("attnum[@name='efficiency']").get("val"))
        assert c["gear_efficiency"][k] == eff
    assert c["shift_time"] == num("Gearbox", "shift time")
    assert c["final_drive"] == num("Rear Differential", "ratio")
    assert c["lsd_slip_bias"] == num("Rear Differential", "max slip bias")
    assert c["lsd_locking_torque"] == num("Rear Differential", "locking input torque")
    assert c["lsd_locking_brake_torque"] == num(
        "Rear Differential", "locking brake input torque"
    )


def test_derived_chassis_figures():
    geo = cars.geometry()
    # x_cg = 0.495 * 1.16 + 0.505 * (-1.44) = -0.1530; a = 1.313, b = 1.287 (SPEC §3).
    assert geo["a"] == pytest.approx(1.313, abs=1e-3)
    assert geo["b"] == pytest.approx(1.287, abs=1e-3)
    # I_z = 1150 (1.94^2 + 0.25 * 4.39^2) / 12 = 1150 * (3.7636 + 4.8180) / 12 = 822.4.
    assert geo["yaw_inertia"] == pytest.approx(822.4, abs=0.1)
    # R = 0.2286 + 0.255 * 0.40 = 0.3306 front, 0.2286 + 0.330 * 0.30 = 0.3276 rear.
    np.testing.assert_allclose(geo["wheel_radius"], [0.3306] * 2 + [0.3276] * 2)
    # 1.22 + 0.1241 + 0.0056 / 2 = 1.3469 front; 1.22 + 0.0714 + 0.008 / 2 = 1.2954.
    np.testing.assert_allclose(geo["wheel_inertia"], [1.3469] * 2 + [1.2954] * 2)


def test_static_loads_sum_to_weight_with_front_share():
    params = cars.active_4wd()
    load = np.asarray(params.static_load, dtype=float)
    assert load.sum() == pytest.approx(1150.0 * 9.80665, rel=1e-6)
    assert load[:2].sum() / load.sum() == pytest.approx(0.495, abs=1e-6)
    # The dynamics' own loads at rest are the static loads.
    at_rest = dynamics.wheel_loads(params, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(at_rest, load, rtol=1e-6)


def test_brakes_and_aero():
    # T = d/2 A mu p rep: 0.19 * 0.005 * 0.38 * 3e7 * 0.54 = 5848.2 N m front,
    # 0.165 * 0.0025 * 0.38 * 3e7 * 0.46 = 2163.15 N m rear.
    np.testing.assert_allclose(cars.brake_torques(), [5848.2] * 2 + [2163.15] * 2)
    aero = cars.aerodynamics()
    # SCx2 = 0.645 * 0.34 * 1.89 = 0.41447 kg/m.
    assert aero["scx2"] == pytest.approx(0.41447, abs=1e-5)
    # g_e = 2 exp(-3 * 0.54^4) = 2 exp(-0.25508) = 1.54969; front 0.7 g_e + 4.92 * 0.4
    # sin 1 deg = 1.08478 + 0.03434 = 1.11912, rear 1.08478 + 4.92 * 0.72 sin 9 deg
    # = 1.08478 + 0.55414 = 1.63892 N s^2/m^2 (SPEC: ~1.1 and ~1.6).
    assert aero["ground_effect"] == pytest.approx(1.54969, abs=1e-5)
    np.testing.assert_allclose(aero["downforce"], [1.11912, 1.63892], atol=1e-4)
    # Total drag: 0.41447 + 1.23 (0.4 sin 1 deg + 0.72 sin 9 deg) = 0.56161 kg/m.
    assert aero["drag"] == pytest.approx(0.56161, abs=1e-4)


def test_engine_and_motor_figures():
    peaks = cars.engine_peaks()
    assert peaks["peak_torque"] == 517.0 and peaks["peak_torque_rpm"] == 5000.0
    # 453 N m * 8000 rpm * 2 pi / 60 = 379.50 kW, at 8000 rpm (TORCS_PHYSICS.md §9).
    assert peaks["peak_power"] == pytest.approx(379504.4, rel=1e-6)
    assert peaks["peak_power_rpm"] == pytest.approx(8000.0, abs=1.0)
    motors = cars.active_4wd().powertrain
    assert isinstance(motors, powertrain.WheelMotors)
    # 517 * 3.5 * 3.25 / 4 = 5880.875 / 4 = 1470.22 N m; 379.5 / 4 = 94.88 kW per motor.
    np.testing.assert_allclose(motors.peak_torque, 1470.21875, rtol=1e-6)
    np.testing.assert_allclose(motors.peak_power, 94876.1, rtol=1e-6)


def test_make_rejects_bad_input():
    with pytest.raises(ValueError, match="unknown car 'hybrid'"):
        cars.make("hybrid")
    with pytest.raises(ValueError, match="skid_factor"):
        cars.make("active", skid_factor=-1.0)
    assert dynamics.action_size(cars.make("active")) == 5
    assert dynamics.action_size(cars.make("passive")) == 2


# -- a car as a value; another TORCS car file -------------------------------------


def test_car_file_reader_gives_car7_exactly():
    figures, filled = car_torcs.read_car(shared_file("torcs", "car7-trb1.xml"))
    assert filled == []
    assert figures == cars.CAR7  # every figure, bit for bit (CAR7 is typed by hand)


def test_a_second_torcs_car_file_builds_both_cars():
    path = shared_file("torcs", "pw-206wrc.xml")
    with pytest.raises(car_torcs.CarFileError, match="lsd_slip_bias"):
        car_torcs.read_car(path)  # a 4WD rally car: its rear differential has none
    figures, filled = car_torcs.read_car(path, fallback=cars.CAR7)
    assert filled == ["lsd_locking_brake_torque", "lsd_locking_torque", "lsd_slip_bias"]
    # Figures read off pw-206wrc.xml by hand.
    assert figures["mass"] == 1350.0
    assert figures["final_drive"] == 6.85  # 4WD: the central differential's ratio
    assert figures["brake_pressure"] == 15000e3  # 15000 kPa
    assert figures["gear_ratios"][0] == 2.232 and len(figures["gear_ratios"]) == 6
    assert figures["wheel_y"] == (0.81, 0.82)
    for name in ("active", "passive"):
        car = cars.build(name, figures=figures, source="pw-206wrc")
        assert float(car.params.mass) == pytest.approx(1350.0)
        assert car.params.mass != cars.make(name).mass
        state = dynamics.init_state(car.params, speed=20.0)
        controls = jnp.array([0.1, 0.5, 0.5, 0.5, 0.5][: car.action_size])
        state, info = dynamics.step(car.params, state, controls)
        assert all(np.all(np.isfinite(np.asarray(v))) for v in info.values())
    passive = cars.make("passive", figures=figures)
    overall = np.asarray(passive.powertrain.gearbox.ratios)
    assert overall[0] * float(passive.powertrain.gearbox.final_drive) == pytest.approx(
        2.232 * 6.85, rel=1e-6
    )


def test_car_file_reader_refuses_bad_files(tmp_path):
    with pytest.raises(car_torcs.CarFileError, match="no such file"):
        car_torcs.read_car(tmp_path / "none.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<params><section name='Car'>")
    with pytest.raises(car_torcs.CarFileError, match="malformed"):
        car_torcs.read_car(bad)
    odd = tmp_path / "odd.xml"
    odd.write_text(
        "<params><section name='Car'>"
        "<attnum name='mass' unit='stone' val='180'/></section></params>"
    )
    with pytest.raises(car_torcs.CarFileError, match="unknown unit 'stone'"):
        car_torcs.read_car(odd)
    with pytest.raises(ValueError, match="car figures lack"):
        cars.make("active", figures={"mass": 1000.0})


def test_a_car_value_is_built_once_and_passed_down(monkeypatch):
    car = cars.build("fixed_split")
    assert car.name == "fixed_split" and car.action_size == 2
    same = jax.tree_util.tree_leaves(cars.make("active"))
    for a, b in zip(jax.tree_util.tree_leaves(car.params), same, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert cars.build(car) is car

    def no_rebuild(*args, **kwargs):
        raise AssertionError("a layer rebuilt the car from its name")

    monkeypatch.setattr(cars, "make", no_rebuild)
    env = env_mod.make_env(car=car, track=trk.stadium(200.0, 60.0))
    assert env.params is car.params and env.car == "fixed_split"
    assert envelopes.envelope(car).car == "fixed_split"  # the shipped table
    plan = baselines.make_plan(car, env.track)
    assert float(plan.peak_slip) == pytest.approx(envelopes.peak_slip(car.params))
    with pytest.raises(ValueError, match="skid_factor"):
        env_mod.make_env(car=car, skid_factor=0.3)


def test_a_training_config_names_another_car_file(tmp_path):
    """`TrainConfig.car_file`: the env of a config trains that file's car (here
    pw-206wrc's 1,350 kg against car7's), and a bad file stops the config."""
    from a4wd_jax import config as cfg
    from a4wd_jax import make_env

    path = shared_file("torcs", "pw-206wrc.xml")
    for name in ("active", "passive"):
        config = cfg.preset("tiny", car=name, car_file=str(path)).validate()
        env = make_env(**config.env_options)
        assert float(env.params.mass) == pytest.approx(1350.0)
        assert env.car == name and env.action_size == cars.kind(name).action_size
    default = make_env(**cfg.preset("tiny").env_options)
    assert float(default.params.mass) == pytest.approx(cars.CAR7["mass"])
    with pytest.raises(ValueError, match="car_file: .*no such file"):
        cfg.preset("tiny", car_file=str(tmp_path / "none.xml")).validate()
