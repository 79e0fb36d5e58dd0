"""The fixed-split car (issue 12, SPEC §7): the active car's motors on one pedal.

Expected values are worked out by hand from ``cars.CAR7`` (see ``tests/test_cars.py``):
per wheel the motor's peak torque is 517 N m x 3.5 x 3.25 / 4 = 1470.22 N m up to the
base speed 94,876 W / 1470.22 N m = 64.5 rad/s, and the brakes' maximum torque is
(d/2) A mu p rep = 0.19 x 0.005 x 0.38 x 3e7 x 0.54 = 5848.2 N m front and
0.165 x 0.0025 x 0.38 x 3e7 x 0.46 = 2163.15 N m rear: a front/rear ratio of 2.7036,
73.0 % of the brake torque on the front axle. Eq. 2 of a zero component is
(0 / 15 - 0.2)^2 = 0.04, of a full one (1 / 15 - 0.2)^2 = 0.017778.

The env rollouts (one standing start on a small oval: full pedal for 2.2 s, a part
pedal, half and full brakes) are compiled once per car for the module.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from a4wd_jax import analysis, cars, dynamics, evaluate, report, train
from a4wd_jax import env as E  # noqa: N812
from a4wd_jax import gym as agym

MOTOR_PEAK = 1470.21875  # [N m] 517 * 3.5 * 3.25 / 4
BRAKES = np.array([5848.2, 5848.2, 2163.15, 2163.15])  # [N m] FL, FR, RL, RR
EQ2_ZERO, EQ2_FULL = 0.04, (1.0 / 15.0 - 0.2) ** 2

# The rollout's pedal: 44 agent steps (2.2 s) full drive from rest, 6 at 0.37, 6 at
# -0.5 (half brakes), 8 at -1 (full brakes); straight, then a little left steer.
PEDAL = np.concatenate([np.ones(44), np.full(6, 0.37), np.full(6, -0.5), -np.ones(8)])
STEER = np.where(np.arange(PEDAL.size) >= 44, 0.05, 0.0)
ACTIONS = np.stack([STEER, PEDAL], axis=1).astype(np.float32)  # [64, 2]


def _rollout(env, actions):
    def body(state, action):
        state = env.step(state, action)
        car = state.pipeline_state.car
        return state, (car, state.info["telemetry"], state.metrics, state.reward)

    return jax.lax.scan(body, env.reset(jax.random.PRNGKey(0)), actions)[1]


@pytest.fixture(scope="module")
def rollouts(oval):
    """(fixed split under ACTIONS, active car under their 4-wheel twin (p, p, p, p))."""
    fixed = E.make_env("fixed_split", oval)
    active = E.make_env("active", oval)
    four = cars.fixed_split_controls(jnp.asarray(ACTIONS))
    out = jax.jit(_rollout)(fixed, ACTIONS), jax.jit(_rollout)(active, four)
    return jax.tree_util.tree_map(np.asarray, out)


# ------------------------------------------------------------------------------------
# The kind and its action map


def test_kinds_name_three_cars_and_reject_others():
    assert cars.KINDS == ("active", "passive", "fixed_split")
    fixed = cars.kind("fixed_split")
    assert (fixed.physics, fixed.action_names, fixed.action_size) == (
        "active",
        ("steer", "pedal"),
        2,
    )
    assert cars.kind("active").action_names == ("steer", "FL", "FR", "RL", "RR")
    assert cars.kind("passive").action_size == 2
    for bad in ("fixed-split", "hybrid", "", None):
        with pytest.raises(ValueError, match="active.*passive.*fixed_split"):
            cars.make(bad)
    with pytest.raises(ValueError, match="unknown car 'fixed'"):
        cars.kind("fixed")
    # An action map on the active car, not a copy: the same parameters, leaf by leaf.
    a, f = cars.make("active"), cars.make("fixed_split")
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(f)
    leaves = jax.tree_util.tree_leaves
    for x, y in zip(leaves(a), leaves(f), strict=True):
        np.testing.assert_array_equal(x, y)
    semi = cars.make("fixed_split", skid_factor=0.3)
    assert float(semi.tire.skid_factor) == pytest.approx(0.3)


def test_action_map_puts_the_pedal_on_every_wheel():
    np.testing.assert_array_equal(
        cars.fixed_split_controls(jnp.array([0.3, -0.4])),
        np.float32([0.3, -0.4, -0.4, -0.4, -0.4]),
    )
    batch = cars.controls("fixed_split", jnp.array([[0.1, 1.0], [-1.0, 0.25]]))
    np.testing.assert_array_equal(
        batch, np.float32([[0.1, 1, 1, 1, 1], [-1, 0.25, 0.25, 0.25, 0.25]])
    )
    same = jnp.array([0.2, 0.5, -0.5, 1.0, 0.0])
    np.testing.assert_array_equal(cars.controls("active", same), same)
    with pytest.raises(ValueError, match="takes 2 action components"):
        cars.controls("fixed_split", same)
    with pytest.raises(ValueError, match="takes 5 action components"):
        cars.controls("active", jnp.zeros(2))


def test_part_pedal_is_linear_in_motor_torque_and_brake_torque():
    params = cars.make("fixed_split")
    # 10 m/s: every wheel below the motors' base speed (10 / 0.3276 = 30.5 rad/s).
    state = dynamics.init_state(params, speed=10.0)
    step = jax.jit(lambda c: dynamics.step(params, state, c)[1])
    for pedal in (1.0, 0.6, 0.25):
        info = step(cars.controls("fixed_split", jnp.array([0.0, pedal])))
        np.testing.assert_allclose(
            info["drive_torque"], [pedal * MOTOR_PEAK] * 4, rtol=1e-6
        )
        np.testing.assert_array_equal(info["brake_torque"], np.zeros(4))
    for pedal in (-1.0, -0.25):
        info = step(cars.controls("fixed_split", jnp.array([0.0, pedal])))
        np.testing.assert_allclose(info["brake_torque"], -pedal * BRAKES, rtol=1e-6)
        np.testing.assert_array_equal(info["drive_torque"], np.zeros(4))


# ------------------------------------------------------------------------------------
# Through the env: the active car, bit for bit


def test_env_drives_exactly_the_active_car_under_the_pedal_on_all_wheels(rollouts):
    (car_f, tel_f, met_f, rew_f), (car_a, tel_a, met_a, rew_a) = rollouts
    leaves = jax.tree_util.tree_leaves
    for x, y in zip(leaves(car_f), leaves(car_a), strict=True):
        np.testing.assert_array_equal(x, y)
    assert set(tel_f) == set(tel_a) and "gear" not in tel_f
    for key in tel_f:
        np.testing.assert_array_equal(tel_f[key], tel_a[key], err_msg=key)
    for key in met_f:
        if key != "reward_action":
            np.testing.assert_array_equal(met_f[key], met_a[key], err_msg=key)
    assert not np.any(met_f["term_off_track"] + met_f["term_damage"])
    # Eq. 2 counts the components the agent sent: 2 for the fixed split, 5 for the
    # active car (SPEC §1); at steer 0, pedal 1: 0.04 + 0.017778 against
    # 0.04 + 4 x 0.017778.
    assert met_f["reward_action"][0] == pytest.approx(EQ2_ZERO + EQ2_FULL, rel=1e-5)
    assert met_a["reward_action"][0] == pytest.approx(EQ2_ZERO + 4 * EQ2_FULL, rel=1e-5)
    np.testing.assert_allclose(
        rew_f - rew_a, met_a["reward_action"] - met_f["reward_action"], atol=1e-6
    )


def test_standing_start_accelerates_like_the_active_car_at_full_torque(rollouts):
    (_, tel, _, _), _ = rollouts
    # From rest every wheel gets the motor's peak torque (below the base speed).
    np.testing.assert_allclose(tel["drive_torque"][0], [MOTOR_PEAK] * 4, rtol=1e-6)
    # 0-100 km/h: the active car's 2.15 s (docs/physics.md checks,
    # tests/test_dynamics.py), here seen at the 0.05 s agent steps.
    first = tel["time"][np.argmax(tel["speed"] >= 100 / 3.6)]
    assert 2.05 <= first <= 2.20, first


def test_brakes_keep_their_own_front_rear_ratio(rollouts):
    (_, tel, _, _), _ = rollouts
    half, full = tel["brake_torque"][50:56], tel["brake_torque"][56:]
    np.testing.assert_allclose(half, np.broadcast_to(BRAKES / 2, half.shape), rtol=1e-6)
    np.testing.assert_allclose(full, np.broadcast_to(BRAKES, full.shape), rtol=1e-6)
    np.testing.assert_array_equal(tel["drive_torque"][50:], 0.0)
    front = full[:, :2].sum(1) / full.sum(1)
    np.testing.assert_allclose(front, 5848.2 / (5848.2 + 2163.15), rtol=1e-6)  # 0.730
    np.testing.assert_allclose(full[:, 0] / full[:, 2], 2.70356, rtol=1e-5)
    # Braking slows the car.
    assert tel["vx"][-1] < tel["vx"][49] - 5.0


def test_env_and_gym_interface_and_errors(oval):
    env = E.make_env("fixed_split", oval)
    assert (env.car, env.action_size, env.action_names) == (
        "fixed_split",
        2,
        ("steer", "pedal"),
    )
    assert env.config.car == "fixed_split"
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="takes 2 action components"):
        jax.eval_shape(env.step, state, jnp.zeros(5))
    passive = cars.make("passive")
    with pytest.raises(ValueError, match="drives the active car's parameters"):
        jax.eval_shape(
            lambda s, a: E.step(passive, env.track, env.config, s, a),
            state,
            jnp.zeros(2),
        )
    with pytest.raises(ValueError, match="unknown car 'hybrid'"):
        E.make_env("hybrid", oval)
    with pytest.raises(ValueError, match="fixed_split"):
        E.EnvConfig(car="fixed")
    gym_env = agym.make("fixed_split", oval)
    assert gym_env.action_space.shape == (2,) and gym_env.car == "fixed_split"
    assert gym_env.action_names == ("steer", "pedal")
    assert agym.make_vec(3, "fixed_split", oval).action_space.shape == (3, 2)


# ------------------------------------------------------------------------------------
# Telemetry files, training, evaluation and analysis


def test_telemetry_files_record_the_car_and_old_files_are_guessed(tmp_path):
    tel = {"time": np.arange(3, dtype=np.float32), "speed": np.ones(3, np.float32)}
    analysis.save_telemetry(tmp_path / "lap.npz", tel, "fixed_split")
    back, car = analysis.load_telemetry(tmp_path / "lap.npz")
    assert car == "fixed_split" and set(back) == set(tel)
    with np.load(tmp_path / "lap.npz") as raw:  # readable without pickle
        assert raw["car"].dtype.kind == "U"
    # Files written before the name was recorded: the old guess from "gear".
    np.savez(tmp_path / "old_active.npz", **tel)
    np.savez(tmp_path / "old_passive.npz", gear=np.ones(3, np.float32), **tel)
    assert analysis.load_telemetry(tmp_path / "old_active.npz")[1] == "active"
    assert analysis.load_telemetry(tmp_path / "old_passive.npz")[1] == "passive"
    named = analysis.load_telemetry(tmp_path / "old_active.npz", fallback="fixed_split")
    assert named[1] == "fixed_split"
    assert analysis.load_telemetry(tmp_path / "lap.npz", fallback="active")[1] == (
        "fixed_split"
    )
    with pytest.raises(ValueError, match="car"):
        analysis.save_telemetry(tmp_path / "x.npz", {"car": np.zeros(1)}, "active")


def test_cli_trains_evaluates_and_compares_the_three_cars(
    oval, rollouts, tmp_path, capsys
):
    run = tmp_path / "run"
    args = ["--preset", "tiny", "--car", "fixed_split", "--track", oval]
    args += ["--total-steps", "256", "--eval-every", "256", "--out", str(run)]
    args += ["--set", "finish_distance=300", "--set", "time_limit=20", "--no-progress"]
    assert train.main(args) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["car"] == "fixed_split"
    header = (run / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"policy_std_steer", "policy_std_pedal"} <= set(header)
    (lap,) = sorted((run / "evals").glob("step_*.npz"))
    assert analysis.load_telemetry(lap)[1] == "fixed_split"
    record = serialization.msgpack_restore((run / "policy.msgpack").read_bytes())
    assert record["car"] == "fixed_split"
    assert record["params"]["params"]["policy_head"]["kernel"].shape[-1] == 2

    out = tmp_path / "evaluation"
    assert evaluate.main([str(run), "--checkpoint", "latest", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["car"] == "fixed_split"
    assert analysis.load_telemetry(out / "lap_0.npz")[1] == "fixed_split"

    # report --compare: the run, an active lap that names its car, and a passive
    # lap written before the car's name was recorded (guessed from "gear").
    (_, tel, _, _), _ = rollouts
    analysis.save_telemetry(tmp_path / "active.npz", tel, "active")
    np.savez(tmp_path / "old_passive.npz", gear=np.ones_like(tel["time"]), **tel)
    compare = [str(tmp_path / "active.npz"), str(tmp_path / "old_passive.npz")]
    code = report.main(
        [str(run), "--compare", *compare, "--track", oval, "--out", str(tmp_path / "a")]
    )
    assert code == 0, capsys.readouterr().err
    written = json.loads((tmp_path / "a" / "analysis.json").read_text())
    assert [s["car"] for s in written["sources"]] == [
        "fixed_split",
        "active",
        "passive",
    ]
    assert len(written["phase_gain_percent"]) == 2
    # A lap file naming a car this code does not know is refused, not guessed.
    analysis.save_telemetry(tmp_path / "odd.npz", tel, "hybrid")
    assert report.main([str(tmp_path / "odd.npz"), "--track", oval]) == 2
    assert "unknown car 'hybrid'" in capsys.readouterr().err
