"""The classical controller (issue 12, SPEC §7): its stages against hand
calculations, and its laps against the QSS reference."""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import baselines, cars, envelopes, evaluate, make_env, qss, rundir
from a4wd_jax.baselines import ClassicalGains

PARAMS = cars.make("active")


def test_allocation_splits_by_load_and_makes_the_yaw_moment():
    fz = jnp.array([3000.0, 3000.0, 2000.0, 2000.0])
    grip = jnp.full(4, 1e5)
    even = baselines.allocate(1000.0, 0.0, fz, grip, PARAMS)
    np.testing.assert_allclose(even, [300.0, 300.0, 200.0, 200.0], rtol=1e-6)
    # 500 N m: the front axle (60 % of the load) takes 300 N m over its 1.68 m
    # track, the rear 200 N m over 1.60 m; + on the right wheels.
    f = baselines.allocate(1000.0, 500.0, fz, grip, PARAMS)
    df, dr = 300.0 / 1.68, 200.0 / 1.60
    np.testing.assert_allclose(
        f, [300.0 - df, 300.0 + df, 200.0 - dr, 200.0 + dr], rtol=1e-5
    )
    y = np.asarray(PARAMS.wheel_y)
    assert float(jnp.sum(f)) == pytest.approx(1000.0, rel=1e-5)
    assert float(np.sum(-y * np.asarray(f))) == pytest.approx(500.0, rel=1e-5)


def test_allocation_keeps_each_wheel_within_its_grip():
    fz = jnp.array([3000.0, 3000.0, 2000.0, 2000.0])
    grip = jnp.array([100.0, 400.0, 150.0, 50.0])
    f = baselines.allocate(-5000.0, 0.0, fz, grip, PARAMS)
    np.testing.assert_allclose(f, -grip)


def test_slip_cut_acts_only_beyond_the_limit_in_the_torque_direction():
    torque = jnp.array([100.0, 100.0, -100.0, -100.0])
    slip = jnp.array([0.1, 0.165, -0.165, 0.3])
    cut = baselines.slip_cut(torque, slip, 0.15, ClassicalGains(k_slip=4.0))
    # 0.165 is 10 % beyond 0.15: 1 - 4 x 0.1; a braking wheel spinning forward
    # (slip > 0) is not cut.
    np.testing.assert_allclose(cut, [1.0, 0.6, 0.6, 1.0], rtol=1e-5)
    deep = baselines.slip_cut(
        torque, jnp.array([1.0, 1.0, -1.0, -1.0]), 0.15, ClassicalGains()
    )
    np.testing.assert_allclose(deep, [0.2, 0.2, 0.2, 0.2])


def test_yaw_rate_reference_and_its_cap():
    # L = 1.313 + 1.287 = 2.6 m: v delta / L, capped at a_y / v.
    r = baselines.yaw_rate_reference(0.05, 20.0, PARAMS, ClassicalGains(), 100.0)
    assert float(r) == pytest.approx(20.0 * 0.05 / 2.6, rel=1e-5)
    capped = baselines.yaw_rate_reference(0.05, 20.0, PARAMS, ClassicalGains(), 5.0)
    assert float(capped) == pytest.approx(0.25, rel=1e-6)
    k = ClassicalGains(understeer=0.002)
    r = baselines.yaw_rate_reference(0.05, 20.0, PARAMS, k, 100.0)
    assert float(r) == pytest.approx(1.0 / (2.6 + 0.8), rel=1e-5)


def test_one_pedal_is_the_smallest_wheel_ratio():
    full = jnp.full(4, 1000.0)
    drive = baselines.pedal_action(
        jnp.array([100.0, 200.0, 300.0, 400.0]), full, PARAMS
    )
    assert float(drive) == pytest.approx(0.1, rel=1e-6)
    brake = baselines.pedal_action(
        jnp.array([-1000.0, -1000.0, -500.0, -500.0]), full, PARAMS
    )
    # brakes 5848.2 (front) and 2163.15 N m (rear): the front ratio is smaller.
    assert float(brake) == pytest.approx(-1000.0 / 5848.2, rel=1e-5)


def test_torque_action_maps_drive_to_the_motor_limit_and_brake_to_the_brakes():
    omega = jnp.zeros(4)  # below the base speed: the peak torque 1470.2 N m
    act = baselines.torque_action(
        jnp.array([735.1, 2000.0, -1081.6, -9000.0]), omega, PARAMS
    )
    np.testing.assert_allclose(act, [0.5, 1.0, -1081.6 / 2163.15, -1.0], rtol=1e-4)


_LAPS: dict = {}


def classical_lap(car: str):
    """(telemetry of the steps that count, finished?) of the controller's lap (once
    per car and test process)."""
    if car not in _LAPS:
        env = make_env(car, "brondehach")
        plan = baselines.make_plan(car, env.track)
        run = jax.jit(lambda k: baselines.drive_classical(env, plan, k))
        tel, metrics, alive = jax.device_get(run(jax.random.PRNGKey(0)))
        alive = np.asarray(alive, bool)
        finished = bool(np.asarray(metrics["term_finish"])[alive][-1] > 0)
        _LAPS[car] = ({k: np.asarray(v)[alive] for k, v in tel.items()}, finished)
    return _LAPS[car]


@pytest.mark.parametrize("car", cars.KINDS)
def test_the_classical_controller_laps_within_8_percent_of_the_qss_lap(car):
    """Issue 12's target: a standing-start lap within 8 % of the car's QSS lap."""
    tel, finished = classical_lap(car)
    assert finished
    lap = float(tel["lap_time"][-1])
    qss_time = qss.qss_lap(car)["standing"]["lap_time"]
    assert qss_time < lap < 1.08 * qss_time, (lap, qss_time)
    assert np.all(np.isfinite(tel["speed"]))


@pytest.mark.parametrize("car", cars.KINDS)
def test_the_controllers_lap_lies_inside_the_envelope(car):
    """The envelope's second validation on the controller's lap: no quasi-steady
    sample more than 3 % outside it (and the lap has plenty of such samples)."""
    tel, _ = classical_lap(car)
    check = qss.lap_outside_envelope(envelopes.envelope(car), tel)
    assert check["checked"] > 500
    assert check["outside"] == 0, check


def test_evaluate_drives_the_controller_without_a_run(tmp_path, capsys):
    rc = evaluate.main(
        ["--controller", "classical", "--car", "fixed_split", "--out", str(tmp_path)]
    )
    assert rc == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["car"] == "fixed_split" and summary["laps"][0]["finished"]
    from a4wd_jax import analysis

    tel, car = analysis.load_telemetry(tmp_path / "lap_0.npz")
    assert car == "fixed_split" and tel["time"].size == summary["laps"][0]["steps"]
    assert "classical controller, fixed_split car" in capsys.readouterr().out

    # The QSS overlay: report --qss puts the car's reference beside the lap.
    from a4wd_jax import report

    assert report.main([str(tmp_path / "lap_0.npz"), "--qss"]) == 0
    written = json.loads((tmp_path / "analysis" / "analysis.json").read_text())
    ref = written["runs"]["lap_0"]["qss"]
    qss_time = qss.qss_lap("fixed_split")["standing"]["lap_time"]
    assert ref["standing_lap_time"] == pytest.approx(qss_time, rel=1e-6)
    lap = summary["laps"][0]["lap_time"]
    assert ref["lap_over_qss"] == pytest.approx(lap / qss_time, rel=1e-6)


def test_qss_telemetry_is_the_standing_lap_on_the_centre_line_distance():
    tel = qss.qss_telemetry("active")
    lap = qss.qss_lap("active")["standing"]
    np.testing.assert_allclose(tel["speed"], lap["v"], rtol=1e-6)
    assert tel["time"][-1] == pytest.approx(lap["lap_time"], rel=1e-6)
    assert np.isinf(tel["lap_time"][:-1]).all()
    # The standing-start lap runs from the start normal to the finish at 3900 m of
    # the centre line: the distance channel starts at 0, ends there, and grows.
    assert tel["episode_distance"][0] == 0.0
    assert tel["episode_distance"][-1] == pytest.approx(3900.0, abs=1e-2)
    assert np.all(np.diff(tel["episode_distance"]) > 0.0)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--controller", "classical"], "--car"),
        (["--controller", "classical", "--car", "active", "some_run"], "no run"),
        ([], "run directory"),
    ],
)
def test_evaluate_refuses_a_half_given_controller(argv, message, capsys):
    with pytest.raises(SystemExit):
        evaluate.main(argv)
    assert message in capsys.readouterr().err


def test_evaluate_names_an_unknown_car(capsys):
    rc = evaluate.main(["--controller", "classical", "--car", "tricycle"])
    assert rc == 2 and "tricycle" in capsys.readouterr().err


def test_envelope_scale_is_one_on_the_boundary_and_linear_inside():
    env = envelopes.envelope("active")
    v = float(env.v[6])  # a grid speed: the boundary is a table value there
    top = env.a_x_max[6, 0]
    for frac in (1.0, 0.5, 1.2):
        scale = qss.envelope_scale(env, v, frac * top, 0.0)
        assert float(scale[0]) == pytest.approx(frac, rel=1e-6)
    # The lateral limit is a table point too: (coasting a_t, a_y,max), either side.
    corner = np.array([env.a_x_max[6, -1], -env.a_y_max[6]])
    for frac in (0.8, 1.1):
        scale = qss.envelope_scale(env, v, *(frac * corner))
        assert float(scale[0]) == pytest.approx(frac, rel=1e-6)


def _steady_lap(n=40, dt=0.05):
    t = np.arange(n) * dt
    v = 30.0 + 2.0 * t  # 2 m/s^2 on a straight, the wheels rolling with the body
    return {
        "time": t,
        "vx": v,
        "vy": np.zeros(n),
        "ax": np.full(n, 2.0),
        "ay": np.zeros(n),
        "yaw_rate": np.zeros(n),
        "wheel_speed": np.repeat(v[:, None], 4, axis=1),
    }


def test_quasi_steady_keeps_steady_samples_and_drops_transients():
    lap = _steady_lap()
    assert qss.quasi_steady(lap)[1:-1].all()
    # One step whose a_x zig-zags (+1 m/s^2 then back): a central difference sees
    # no change there; its neighbours' one-sided rates do (20 m/s^3).
    zig = dict(lap, ax=lap["ax"] + np.where(np.arange(40) == 20, 1.0, 0.0))
    keep = qss.quasi_steady(zig)
    assert not keep[19:22].any() and keep[5:18].all()
    # A wheel spinning down (its rim 3 m/s^2 slower than the body) is a transient.
    spin = dict(lap, wheel_speed=lap["wheel_speed"].copy())
    spin["wheel_speed"][10:, 0] -= 0.15 * np.arange(30)
    assert not qss.quasi_steady(spin)[11:-1].any()
    # A spin's onset: the body slip grows by 0.01 rad per 0.05 s step, so the path
    # turns 0.2 rad/s slower than the body: v d(beta)/dt = 30 * 0.2 = 6 m/s^2 at
    # the start, over 2 m/s^2 (yaw rate, jerk and wheels stay steady).
    drift = dict(lap, vx=lap["vx"].copy(), vy=lap["vy"].copy())
    beta = np.where(np.arange(40) >= 20, 0.01 * (np.arange(40) - 20), 0.0)
    drift["vx"], drift["vy"] = lap["vx"] * np.cos(beta), lap["vx"] * np.sin(beta)
    keep = qss.quasi_steady(drift)
    assert keep[1:19].all() and not keep[20:-1].any()


def test_effective_wheel_inertia_by_hand():
    # From the car's figures (cars.py): passive in 4th gear, front wheel
    # 1.3469 / 0.983 + 0.0064 (1.54 x 3.25)^2 / 4 = 1.370193 + 0.040080, the rear
    # 1.2954 / 0.983 + 0.040080 = 1.317803 + 0.040080; the motor cars' wheels carry
    # their own inertia.
    passive = qss.effective_wheel_inertia(cars.make("passive"), np.array([3, 0]))
    assert passive[0] == pytest.approx([1.410273, 1.410273, 1.357883, 1.357883])
    # 1st gear: 1.3469 / 0.955 + 0.003 (3.5 x 3.25)^2 / 4 = 1.410366 + 0.097043
    assert passive[1, 0] == pytest.approx(1.507409, rel=1e-6)
    active = qss.effective_wheel_inertia(cars.make("active"))
    assert active == pytest.approx([1.3469, 1.3469, 1.2954, 1.2954])
    with pytest.raises(ValueError, match="gear"):
        qss.effective_wheel_inertia(cars.make("passive"))


@pytest.mark.parametrize("car", ["active", "passive"])
def test_spin_inertia_ties_the_simulators_road_force_to_the_spin(car):
    """One physics step of the simulator with the wheels spinning 5 % faster than
    the road at full drive: its tyre force and spin change obey ``R F_t = T_d -
    J_spin d omega / dt`` with the inertia `qss.spin_inertia` rebuilds from the
    step's logged channels (for the passive car at its logged gear)."""
    from a4wd_jax import dynamics

    params = cars.make(car)
    state = dynamics.init_state(params, speed=30.0)
    state = state.replace(wheel_omega=state.wheel_omega * 1.05)
    controls = jnp.array([0.0, 1.0, 1.0, 1.0, 1.0] if car == "active" else [0.0, 1.0])
    new, info = jax.jit(dynamics.step)(params, state, controls)
    tel = {k: np.asarray(v, float)[None] for k, v in info.items()}
    d_omega = np.asarray(new.wheel_omega, float) - np.asarray(state.wheel_omega)
    radius = np.asarray(params.wheel_radius, float)
    spin = qss.spin_inertia(params, tel)[0]
    road = tel["drive_torque"][0] - spin * d_omega / dynamics.DT
    # float32 state: the wheel's ~95 rad/s carry 1e-5 rad/s, 2e-5 of its change.
    np.testing.assert_allclose(radius * tel["fx"][0], road, rtol=2e-3)
    assert np.all(d_omega < -0.1)  # the tyres brake the spinning wheels
    # Without the spin step's lag (dt R k) the balance misses (by 13-16 % of R F_t
    # here, past the tyre's peak where its secant stiffness is lowest).
    bare = qss.effective_wheel_inertia(params, np.rint(tel.get("gear", [1.0])) - 1)
    miss = tel["drive_torque"][0] - np.reshape(bare, -1) * d_omega / dynamics.DT
    assert np.all(np.abs(miss - radius * tel["fx"][0]) > 0.1 * radius * tel["fx"][0])


def _slipping_lap(slip=0.01, fx=1000.0):
    """The steady lap with each wheel driving at a slip ratio ``slip`` and a force
    ``fx`` (N), straight ahead (no slip angle, no lateral force)."""
    lap = _steady_lap()
    radius = np.array([0.3306, 0.3306, 0.3276, 0.3276])
    lap["wheel_omega"] = (1.0 + slip) * lap["vx"][:, None] / radius
    lap["wheel_speed"] = lap["wheel_omega"] * radius
    n = lap["time"].size
    lap.update(
        slip_ratio=np.full((n, 4), slip),
        slip_angle=np.zeros((n, 4)),
        fx=np.full((n, 4), fx),
        fy=np.zeros((n, 4)),
    )
    return lap, radius


def test_a_wheel_falling_behind_in_one_step_is_not_quasi_steady():
    # Every wheel accelerating with the body at constant slip: nothing released.
    params = cars.make("active")
    lap, radius = _slipping_lap()
    assert np.abs(qss.driveline_release(params, lap)).max() < 1e-9
    assert qss.quasi_steady(lap, params=params)[1:-1].all()
    # Both front wheels dip by 0.05 rad/s at sample 20 (t = 1 s, v = 32 m/s) and
    # recover: each step's rim rate is 2.02 -/+ 0.05 x 0.3306 / 0.05 = 0.33 m/s^2
    # off the body's, so the rim check passes. By hand: the spin step's lag
    # dt R^2 (F / s) / sqrt(v^2 + v_reg^2) = dt R^2 fx / (slip v) (straight ahead
    # the regularisation cancels) = 0.002 x 0.3306^2 x 1000 / (0.01 x 32.0) = 0.68310
    # kg m^2, so J = 1.3469 + 0.68310 = 2.03000 per front wheel. Into the dip each
    # falls behind by 1 rad/s^2 less the trim's own lower rate at the step's mean
    # omega, 1.01 x 0.025 x 2 / 31.95 / 1.01 = 0.00156: 0.99844 rad/s^2. The release
    # is 2 x 2.03000 x 0.99844 / 0.3306 / 1150 = 1.06622e-2 m/s^2, 0.53 % of the
    # 2 m/s^2: kept. Out of it (t = 1.05 s, v = 32.1 m/s, J = 1.3469 + 0.68097):
    # -2 x 2.02787 x 1.00156 / 0.3306 / 1150 = -1.06843e-2.
    dip = dict(lap, wheel_omega=lap["wheel_omega"].copy())
    dip["wheel_omega"][20, :2] -= 0.05
    dip["wheel_speed"] = dip["wheel_omega"] * radius
    release = qss.driveline_release(params, dip)
    assert release[20] == pytest.approx(1.06622e-2, rel=1e-4)
    assert release[21] == pytest.approx(-1.06843e-2, rel=1e-4)
    assert np.abs(np.delete(release, [20, 21])).max() < 1e-9
    assert qss.quasi_steady(dip, params=params)[1:-1].all()
    # A dip of 0.25 rad/s: rims 1.65 m/s^2 off the body (still under the rim
    # check's 2), a release five times larger, 2.7 % of the acceleration: both
    # steps go; without the car's parameters the check cannot see it.
    dip["wheel_omega"][20, :2] -= 0.20
    dip["wheel_speed"] = dip["wheel_omega"] * radius
    assert qss.quasi_steady(dip)[1:-1].all()
    keep = qss.quasi_steady(dip, params=params)
    assert not keep[20] and not keep[21]
    assert keep[1:20].all() and keep[22:-1].all()


def test_near_limit_counts_only_samples_that_test_the_envelope():
    # A steady corner at constant speed: a_n = v^2 kappa, chosen as a share of the
    # envelope's own lateral limit at that speed, no a_t (drag ignored: the lap's
    # accelerations are what it measured, so a_t = 0 is a coasting corner).
    env = envelopes.envelope("active")
    n, v = 40, 30.0
    limit = float(env.lateral_limit(v))
    for share, near in ((0.95, n - 2), (0.5, 0)):
        lap = {
            "time": np.arange(n) * 0.05,
            "vx": np.full(n, v),
            "vy": np.zeros(n),
            "ax": np.zeros(n),
            "ay": np.full(n, share * limit),
            "yaw_rate": np.full(n, share * limit / v),
        }
        check = qss.lap_outside_envelope(env, lap)
        assert check["checked"] == n - 2  # the first and last samples are not
        assert check["outside"] == 0 and check["near_limit"] == near, (share, check)


_RESULTS = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "results"


def _committed_laps():
    return sorted(_RESULTS.glob("**/*.npz"))


def _lap_id(path) -> str:
    return str(path.relative_to(_RESULTS).parent)


def _run_folder(path) -> pathlib.Path | None:
    """The training run a committed lap belongs to: the nearest folder above it
    within the results that holds a ``config.json``, or None (the controller's laps)."""
    for folder in pathlib.Path(path).parents:
        if folder == _RESULTS.parent:
            break
        if (folder / "config.json").exists():
            return folder
    return None


def _skid_factor(path) -> float:
    """The tyre skid factor a committed lap was driven at: its run's ``config.json``,
    else 0 (the controller's laps, SPEC §3's default)."""
    folder = _run_folder(path)
    if folder is None:
        return 0.0
    config = json.loads((folder / "config.json").read_text())
    return float(config.get("skid_factor", 0.0))


def _in_progress(path) -> bool:
    """Whether the lap's run is still training: its export holds the checkpoint a
    later chunk resumes from (a run stopped for good exports none), and that
    checkpoint stands before the ``total_steps`` of its ``config.json``."""
    folder = _run_folder(path)
    meta = None if folder is None else rundir.checkpoint_meta(folder)
    if meta is None:
        return False
    budget = json.loads((folder / "config.json").read_text())["total_steps"]
    return meta["env_steps"] < budget


@pytest.mark.parametrize("path", _committed_laps(), ids=_lap_id)
def test_committed_laps_lie_inside_their_cars_envelopes(path):
    """The envelope's second validation on every lap in the repository, against the
    envelope of the car it was driven with (its skid factor included: at 0.3 the
    tyres grip more, ``(1 + k_skid s)``, so the default car's table does not hold)."""
    from a4wd_jax import analysis

    tel, car = analysis.load_telemetry(path)
    skid = _skid_factor(path)
    if skid == 0.0:
        env = envelopes.envelope(car)
    else:
        env = envelopes.shipped_envelope(car, cars.make(car, skid_factor=skid))
        if env is None:
            pytest.skip(
                f"no shipped envelope of the {car} car at skid factor {skid} "
                "(python experiments/envelope_figure.py ships it)"
            )
    check = qss.lap_outside_envelope(env, tel)
    assert check["outside"] == 0, check
    # Not vacuous where it matters: every lap of a complete run, and every controller
    # lap, has at least 25 quasi-steady samples (1.25 s) at 90 % of the envelope or
    # beyond. A sample far inside the envelope cannot show it too small; these can: a
    # table 3 % too small would put them outside (a lap checked only on slow, gentle
    # samples would pass whatever the table). The agents' laps are jerky (the jerk
    # filter keeps 200-400 of their ~1,800 samples), but what the filter keeps is
    # mostly at the limit: on 2026-12-21 the committed laps had 35 (active seed 2) to
    # 874 (classical active) such samples. A run still training is exempt from this
    # floor only (its lap is checked for samples outside all the same): its best
    # policy so far may be one from early in training that laps far from the limit
    # (campaign2's active seed 1 at 18.5 M, 1.30 x its QSS lap, had 22), and the
    # run's later best replaces it.
    if not _in_progress(path):
        assert check["near_limit"] >= 25, check
