"""Analysis functions on synthetic telemetry with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from a4wd_jax import analysis as an
from a4wd_jax import track as trk
from a4wd_jax.files import json_safe

G = an.G


def _car_frame_acc(x, y, yaw, dt):
    """Specific force in the car frame from positions (central differences)."""
    vxw, vyw = np.gradient(x, dt), np.gradient(y, dt)
    axw, ayw = np.gradient(vxw, dt), np.gradient(vyw, dt)
    c, s = np.cos(yaw), np.sin(yaw)
    return c * axw + s * ayw, -s * axw + c * ayw


def test_constant_radius_circle_gives_v2_over_r():
    # Left turn, R = 50 m at v = 20 m/s: a_y = v^2 / R = 8 m/s^2 = 0.8155 g, a_x = 0.
    r, v, dt = 50.0, 20.0, 0.05
    t = np.arange(400) * dt
    phi = v * t / r
    x, y, yaw = r * np.sin(phi), r * (1 - np.cos(phi)), phi
    ax, ay = _car_frame_acc(x, y, yaw, dt)
    tel = {"ax": ax[2:-2], "ay": ay[2:-2]}
    lat, lon = an.gg_points(tel)
    np.testing.assert_allclose(lat, v**2 / r / G, rtol=1e-3)
    np.testing.assert_allclose(lon, 0.0, atol=1e-3)
    np.testing.assert_allclose(an.combined_g(tel), 8.0 / G, rtol=1e-3)
    env = an.gg_envelope(lat, lon, bins=36)
    # Every point is in the bin around 0 deg (pure left): one radius, zero area.
    hit = np.flatnonzero(env["count"])
    assert hit.tolist() == [18]
    assert env["radius"][18] == pytest.approx(8.0 / G, rel=1e-3)
    assert env["area"] == pytest.approx(0.0, abs=1e-9)


def test_envelope_of_a_ring_and_of_a_partial_diagram():
    bins = 36
    theta = np.linspace(-np.pi, np.pi, 3600, endpoint=False) + 1e-4
    ay, ax = 1.5 * np.cos(theta), 1.5 * np.sin(theta)
    env = an.gg_envelope(ay, ax, bins)
    np.testing.assert_allclose(env["radius"], 1.5, rtol=1e-9)
    # Regular 36-gon of circumradius 1.5 g: n/2 sin(2 pi / n) r^2.
    expected = bins / 2 * np.sin(2 * np.pi / bins) * 1.5**2
    assert env["area"] == pytest.approx(expected, rel=1e-9)
    # Only braking (a_x < 0): the envelope is the lower half, the area about half.
    lower = ax < 0
    half = an.gg_envelope(ay[lower], ax[lower], bins)
    assert np.all(half["radius"][half["angle"] > 0.1] == 0.0)
    assert half["area"] == pytest.approx(expected / 2, rel=0.06)


def _corner_telemetry():
    """A straight, braking into a right turn (300-400 m), then driving out.

    Samples every metre. Expected phases: braking 150-279 m (a_x = -1 g, no a_y),
    turn-in 280-299 m (a_x = -0.6 g, a_y = -0.8 g), mid-corner 300-400 m (a_y = -1.2
    g, a_x = 0), exit 401-460 m (a_x = +0.5 g). Minimum speed at 350 m.
    """
    s = np.arange(0.0, 700.0)
    ax = np.where(s < 150, 0.3, 0.0)
    ax = np.where((s >= 150) & (s < 280), -1.0, ax)
    ax = np.where((s >= 280) & (s < 300), -0.6, ax)
    ax = np.where(s > 400, 0.5, ax)
    ay = np.where((s >= 280) & (s < 300), -0.8, 0.0)
    ay = np.where((s >= 300) & (s <= 400), -1.2, ay)
    speed = 30.0 + 0.1 * np.abs(s - 350.0)
    n = s.size
    braking = (s >= 150) & (s < 300)
    torque = np.zeros((n, 4))
    torque[:, [0, 2]] = 300.0  # outside wheels of a right-hander: FL, RL
    torque[:, [1, 3]] = 100.0
    torque[braking] = 0.0
    brake = np.zeros((n, 4))
    brake[:, :2] = 200.0  # front
    brake[:, 2:] = 600.0  # rear
    return {
        "s": s,
        "episode_distance": s,
        "time": s / 30.0,
        "ax": ax * G,
        "ay": ay * G,
        "speed": speed,
        "steer": np.where((s >= 280) & (s <= 400), -0.05, 0.0),
        "drive_torque": torque,
        "brake_torque": brake * braking[:, None],
        "lap_time": np.full(n, np.nan),
    }


TURN = an.Turn("T1", "test", 300.0, 350.0, 400.0, "right", "g")


def test_straight_with_braking_gives_the_phases():
    tel = _corner_telemetry()
    lab = an.label_phases(tel, (TURN,), 1000.0)
    s = tel["s"]
    phase = lab["phase"]
    assert lab["apex"][0] == 350
    np.testing.assert_array_equal(np.flatnonzero(phase == 0), np.arange(150, 280))
    np.testing.assert_array_equal(np.flatnonzero(phase == 1), np.arange(280, 300))
    np.testing.assert_array_equal(np.flatnonzero(phase == 2), np.arange(300, 401))
    np.testing.assert_array_equal(np.flatnonzero(phase == 3), np.arange(401, 461))
    assert np.all(phase[(s < 150) | (s > 460)] == -1)
    stats = an.phase_stats(tel, lab)
    assert stats["braking"]["mean"] == pytest.approx(1.0)
    assert stats["turn_in"]["mean"] == pytest.approx(1.0)  # sqrt(0.6^2 + 0.8^2)
    assert stats["mid_corner"]["p90"] == pytest.approx(1.2)
    assert stats["exit"]["n"] == 60


def test_turn_stats_inside_outside_front_rear():
    tel = _corner_telemetry()
    lab = an.label_phases(tel, (TURN,), 1000.0)
    (row,) = an.turn_stats(tel, (TURN,), lab)
    assert row["min_speed"] == pytest.approx(30.0)
    assert row["mid_abs_steer"] == pytest.approx(np.degrees(0.05))
    # Window 150-460 m (311 samples); drive torque (outside 300, inside 100 N m) in
    # the 161 samples after the braking zone (150-299 m), zero before.
    frac = 161 / 311
    assert row["drive_torque"]["outside"] == pytest.approx(300.0 * frac)
    assert row["drive_torque"]["inside"] == pytest.approx(100.0 * frac)
    assert row["brake_torque"]["front"] == pytest.approx(200.0)
    assert row["brake_torque"]["rear"] == pytest.approx(600.0)
    assert row["phases"]["mid_corner"]["mean"] == pytest.approx(1.2)


def test_known_corner_sequence_is_detected():
    length, n = 1400.0, 1400
    k = np.zeros(n)
    k[200:280] = 1 / 40.0  # left, 2 rad
    k[500:600] = -1 / 30.0  # right, 3.3 rad
    k[800:805] = 1 / 50.0  # a kink of 0.1 rad: not a corner
    k[1000:1050] = -1 / 60.0  # two right-hand arcs 20 m apart: one corner
    k[1070:1120] = -1 / 60.0
    corners = an.detect_corners(k, length)
    assert [c.direction for c in corners] == ["left", "right", "right"]
    assert [c.label for c in corners] == ["C1", "C2", "C3"]
    for c, (lo, hi) in zip(
        corners, [(200, 280), (500, 600), (1000, 1120)], strict=True
    ):
        assert abs(c.start - lo) <= 20 and abs(c.end - hi) <= 20
        assert c.start <= c.apex <= c.end


def test_brondehach_table_matches_its_curvature():
    track = trk.load("brondehach")
    a = trk.to_numpy(track)
    assert float(a["length"]) == pytest.approx(an.BRONDEHACH_LENGTH, abs=0.05)
    turns = an.BRONDEHACH_TURNS
    assert [t.label for t in turns] == [
        "T1",
        "T2",
        "T3",
        "T4",
        "T5",
        "T6",
        "T7",
        "T8",
        "SL",
        "T9",
    ]
    starts = [t.start for t in turns]
    assert starts == sorted(starts)
    regions = an.detect_corners(a["curvature"], float(a["length"]))
    assert len(regions) == 13
    covered = set()
    for r in regions:
        owners = [
            t.label for t in turns if t.start - 1 <= r.start and r.end <= t.end + 1
        ]
        assert len(owners) == 1, (r, owners)
        covered.add(owners[0])
        assert r.direction == next(t.direction for t in turns if t.label == owners[0])
    assert covered == {t.label for t in turns}
    t1, t2 = turns[0], turns[1]
    assert t1.direction == "right" and t1.start < 200 and t1.end > 300
    assert t2.direction == "right" and abs(t2.start - 520) < 60
    assert {t.label for t in turns if t.group == "medium"} == {"T3", "T4", "T8"}
    for labels in an.GROUPS.values():
        assert set(labels) <= {t.label for t in turns}
    assert an.turns_for("brondehach") is turns


def test_phase_gain_and_json_safe():
    a = {"phases": {p: {"mean": 1.25, "p90": 1.5} for p in an.PHASES}}
    b = {"phases": {p: {"mean": 1.0, "p90": 1.5} for p in an.PHASES}}
    b["phases"]["exit"] = {"mean": float("nan"), "p90": float("nan")}
    gain = an.phase_gain(a, b)
    assert gain["braking"]["mean"] == pytest.approx(25.0)
    assert gain["braking"]["p90"] == pytest.approx(0.0)
    assert gain["exit"]["mean"] is None
    assert json_safe({"x": np.float32(np.nan), "y": np.arange(2)}) == {
        "x": None,
        "y": [0, 1],
    }


def test_wheel_usage_by_hand():
    g = G
    # Six steps: two hard-braking ones (all four wheels brake in the first; the
    # fronts drive while the rears brake in the second), a light one, then a left
    # turn (a_y > 0) with the right wheels pushing harder and a right turn.
    ax = np.array([-1.5, -1.2, -0.5, 0.0, 0.0, 0.2]) * g
    ay = np.array([0.0, 0.0, 0.0, 0.5, 1.0, -1.0]) * g
    brake = np.zeros((6, 4))
    drive = np.zeros((6, 4))
    brake[0] = 100.0
    brake[1, 2:] = 100.0
    drive[1, :2] = 50.0
    fx = np.zeros((6, 4))
    fx[3] = (100.0, 300.0, 0.0, 0.0)  # M_z = -0.84 * 100 + 0.84 * 300 = 168 N m
    fx[4] = (0.0, 0.0, 100.0, 600.0)  # M_z = -0.80 * 100 + 0.80 * 600 = 400 N m
    fx[5] = (500.0, 0.0, 0.0, 0.0)  # M_z = -0.84 * 500 = -420 N m
    tel = {"ax": ax, "ay": ay, "brake_torque": brake, "drive_torque": drive, "fx": fx}
    labels = {"phase": np.array([0, 1, 0, 2, 2, 3])}
    mz = an.yaw_moment(tel)
    np.testing.assert_allclose(mz["total"], [0, 0, 0, 168, 400, -420])
    np.testing.assert_allclose(mz["rear"], [0, 0, 0, 0, 400, 0])
    u = an.wheel_usage(tel, labels)
    assert u["hard_braking_steps"] == 2
    assert u["four_wheel_braking"] == pytest.approx(0.5)
    # Braking-zone decelerations (0.5, 1.2, 1.5) g: the 95th percentile by linear
    # interpolation is 1.2 + 0.9 * 0.3 = 1.47 g.
    assert u["decel_p95"] == pytest.approx(1.47)
    assert u["drive_and_brake"] == pytest.approx(1 / 6)
    # Correlation of M_z with a_y over the six corner samples, by the formula.
    m, a = np.array([0, 0, 0, 168, 400, -420.0]), np.array([0, 0, 0, 0.5, 1, -1.0])
    dm, da = m - m.mean(), a - a.mean()
    r = (dm * da).sum() / np.sqrt((dm**2).sum() * (da**2).sum())
    assert u["yaw_moment"]["corr_total"] == pytest.approx(r)
    assert r > 0.9  # the moment follows the turn
    mid = u["yaw_moment"]["phases"]["mid_corner"]
    assert mid["n"] == 2 and mid["moment_mean"] == pytest.approx(284.0)
    assert mid["ay_mean"] == pytest.approx(0.75)
    assert np.isnan(mid["corr"])  # two samples: no correlation reported
    row = an.wheel_usage_row(u)
    assert tuple(row) == an.WHEEL_USAGE_KEYS
    assert row["yaw_moment_mid_corner"] == pytest.approx(284.0)


def test_finding_metrics_by_hand_and_mirrored():
    tel = _corner_telemetry()
    s = tel["s"]
    turn_in = (s >= 280) & (s < 300)
    tel["ay"] = np.where(turn_in, -1.2 * G, tel["ay"])  # turn-in: sqrt(0.6^2+1.2^2) g
    tel["brake_torque"][turn_in, 3] += 100.0  # the inside rear (RR) brakes harder
    medium = an.Turn("T1", "test", 300.0, 350.0, 400.0, "right", "medium")
    f = an.finding_metrics(tel, (medium,), 1000.0)
    assert tuple(f) == an.FINDING_KEYS
    c_turn_in = np.hypot(0.6, 1.2)
    assert f["braking_g"] == pytest.approx(1.0)
    assert f["turn_in_g"] == pytest.approx(c_turn_in)
    assert f["entry_g"] == pytest.approx((130 * 1.0 + 20 * c_turn_in) / 150)
    assert f["mid_corner_steer_deg"] == pytest.approx(np.degrees(0.05))
    # Mid-corner (300-400 m): the outside wheels (FL, RL) drive 300, the inside 100.
    assert f["mid_corner_net_inside"] == pytest.approx(100.0)
    assert f["mid_corner_net_outside"] == pytest.approx(300.0)
    # The inside rear (RR) brakes 100 N m harder than the outside rear in the 20
    # turn-in samples, of 20 + 101 (in the braking phase both rears brake 600).
    assert f["inside_rear_braking"] == pytest.approx(20 / 121)
    # All 311 window samples are in some phase; drive only after the braking zone.
    assert f["corner_drive_outside"] == pytest.approx(300.0 * 161 / 311)
    assert f["corner_drive_inside"] == pytest.approx(100.0 * 161 / 311)
    # Rear share over the 150 braking-zone samples: (2 x 600 + 100 in 20 of them).
    rear, front = 1200.0 + 100.0 * 20 / 150, 400.0
    assert f["medium_brake_rear_share"] == pytest.approx(rear / (rear + front))
    # Not a medium corner: no medium braking zone.
    other = an.finding_metrics(tel, (TURN,), 1000.0)
    assert np.isnan(other["medium_brake_rear_share"])

    # The mirror image (a left turn, wheels swapped left for right) reads the same.
    swap = [1, 0, 3, 2]
    mirror = dict(tel, ay=-tel["ay"], steer=-tel["steer"])
    mirror["drive_torque"] = tel["drive_torque"][:, swap]
    mirror["brake_torque"] = tel["brake_torque"][:, swap]
    left = an.Turn("T1", "test", 300.0, 350.0, 400.0, "left", "medium")
    g = an.finding_metrics(mirror, (left,), 1000.0)
    for k in an.FINDING_KEYS:
        assert g[k] == pytest.approx(f[k]), k
    tel["fx"] = np.zeros_like(tel["drive_torque"])  # analyse reads the yaw moment too
    assert an.analyse(tel, (medium,), 1000.0)["findings"] == f


def test_seed_band_by_hand():
    inf = np.inf
    curves = [
        ([1, 2, 3], [inf, 90.0, 80.0]),
        ([1, 2, 3], [inf, inf, 84.0]),
        ([1, 2], [100.0, np.nan]),  # a shorter run; NaN: no value at step 2
    ]
    b = an.seed_band(curves)
    np.testing.assert_array_equal(b["steps"], [1, 2, 3])
    np.testing.assert_array_equal(b["n"], [3, 2, 2])
    # step 1: (inf, inf, 100) -> median inf, only finite value 100;
    # step 2: (90, inf) -> median inf (half are inf); step 3: (80, 84) -> 82.
    assert b["median"][0] == inf and b["median"][1] == inf
    assert b["median"][2] == pytest.approx(82.0)
    np.testing.assert_allclose(b["low"], [100.0, 90.0, 80.0])
    np.testing.assert_allclose(b["high"], [100.0, 90.0, 84.0])
    empty = an.seed_band([])
    assert empty["steps"].size == 0


def test_an_exit_overlapping_the_next_turn_keeps_its_own_sides():
    # The right-hander's window ends 60 m after it (460 m); a left-hander from
    # 470 m has its window from the right-hander's end (400 m): 400-460 m overlap.
    tel = _corner_telemetry()
    left = an.Turn("T2", "test", 470.0, 495.0, 520.0, "left", "g")
    lab = an.label_phases(tel, (TURN, left), 1000.0)
    exit_ = np.arange(401, 461)
    assert np.all(lab["turn"][exit_] == 1)  # the window's label: the later turn
    assert np.all(lab["phase"][exit_] == 3) and np.all(lab["phase_turn"][exit_] == 0)
    side = an.side_wheels(lab, (TURN, left))
    assert np.all(side["inside_front"][exit_] == 1)  # FR: a right-hander's inside
    assert np.all(side["outside_rear"][exit_] == 2)  # RL


def test_torque_vectoring_by_hand_and_mirrored():
    """Four mid-corner samples of a left-hander and two exit samples of a
    right-hander (labels given): moments signed into the turn, inside/outside net
    torques per wheel, by hand."""
    left = an.Turn("L", "test", 0.0, 50.0, 100.0, "left", "medium")
    right = an.Turn("R", "test", 200.0, 250.0, 300.0, "right", "medium")
    labels = {
        "phase": np.array([2, 2, 2, 2, 3, 3, -1]),
        "phase_turn": np.array([0, 0, 0, 0, 1, 1, -1]),
    }
    fx = np.zeros((7, 4))
    fx[0] = (100.0, 300.0, 0.0, 0.0)  # M_z = 0.84 * (300 - 100) = 168: into a left
    fx[1] = (0.0, 0.0, 600.0, 100.0)  # M_z = -0.80 * 500 = -400: out of it
    fx[4] = (0.0, 0.0, 100.0, 600.0)  # +400 in a right-hander: out of it
    fx[5] = (500.0, 0.0, 0.0, 0.0)  # -420 in a right-hander: into it
    drive = np.zeros((7, 4))
    brake = np.zeros((7, 4))
    drive[:4] = (100.0, 300.0, 100.0, 300.0)  # left-hander: outside (FR, RR) 300
    brake[4:6, 1] = 50.0  # right-hander: the inside front (FR) brakes 50
    drive[4:6, 0] = 200.0  # its outside front drives 200
    ay = np.array([5.0, 6.0, 7.0, 8.0, -5.0, -6.0, 0.0])
    tel = {"fx": fx, "drive_torque": drive, "brake_torque": brake, "ay": ay}
    tv = an.torque_vectoring(tel, labels, (left, right))
    mid, ex = tv["mid_corner"], tv["exit"]
    assert mid["n"] == 4 and ex["n"] == 2
    assert mid["moment_into"] == pytest.approx((168.0 - 400.0) / 4)
    assert mid["moment_into_front"] == pytest.approx(168.0 / 4)
    assert mid["moment_into_rear"] == pytest.approx(-400.0 / 4)
    assert mid["net_outside"] == pytest.approx(300.0)
    assert mid["net_inside"] == pytest.approx(100.0)
    assert mid["outside_minus_inside"] == pytest.approx(200.0)
    assert ex["moment_into"] == pytest.approx((-400.0 + 420.0) / 2)
    # Outside (FL, RL): (200 + 0) / 2; inside (FR, RR): (-50 + 0) / 2.
    assert ex["net_outside"] == pytest.approx(100.0)
    assert ex["net_inside"] == pytest.approx(-25.0)
    assert tv["braking"]["n"] == 0 and np.isnan(tv["braking"]["moment_into"])
    m = np.array([168.0, -400.0, 0.0, 0.0])
    assert mid["corr"] == pytest.approx(np.corrcoef(m, ay[:4])[0, 1])

    # The mirror image (turns and wheels swapped left for right) reads the same.
    swap = [1, 0, 3, 2]
    mirror = {
        "fx": fx[:, swap],
        "drive_torque": drive[:, swap],
        "brake_torque": brake[:, swap],
        "ay": -ay,
    }
    flipped = (
        an.Turn("L", "test", 0.0, 50.0, 100.0, "right", "medium"),
        an.Turn("R", "test", 200.0, 250.0, 300.0, "left", "medium"),
    )
    tm = an.torque_vectoring(mirror, labels, flipped)
    for p in ("mid_corner", "exit"):
        for k, v in tv[p].items():
            assert tm[p][k] == pytest.approx(v, nan_ok=True), (p, k)


def test_phase_gain_by_hand():
    """Percent gain of a over b per phase: 100 (a / b - 1); None where b has none."""

    def run(values):
        return {"phases": {p: {"mean": m, "p90": q} for p, (m, q) in values.items()}}

    a = run(
        {
            "braking": (1.2, 1.5),
            "turn_in": (0.9, 1.0),
            "mid_corner": (1.0, 1.1),
            "exit": (0.5, 0.6),
        }
    )
    b = run(
        {
            "braking": (1.0, 1.2),
            "turn_in": (1.0, 1.25),
            "mid_corner": (1.0, 1.0),
            "exit": (float("nan"), 0.0),
        }
    )
    g = an.phase_gain(a, b)
    assert g["braking"]["mean"] == pytest.approx(20.0)
    assert g["braking"]["p90"] == pytest.approx(25.0)
    assert g["turn_in"]["mean"] == pytest.approx(-10.0)
    assert g["turn_in"]["p90"] == pytest.approx(-20.0)
    assert g["mid_corner"]["mean"] == pytest.approx(0.0)
    assert g["mid_corner"]["p90"] == pytest.approx(10.0)
    assert g["exit"] == {"mean": None, "p90": None}
