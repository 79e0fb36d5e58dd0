"""Minimum-curvature race line (a4wd_jax.raceline), checked against geometry worked
out here: a circle's line is the outer circle less the margin, a long straight's line
is straight, the line keeps the margin from the edge polylines, the finish crossing
found by projecting the line on the centre polyline, and an independent bounded
least-squares solver for the QP."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import lsq_linear
from scipy.spatial import cKDTree

from a4wd_jax import raceline as rl
from a4wd_jax import track as tk
from tests.conftest import shared_file

M = rl.DEFAULT_MARGIN  # 0.97 + 0.5 m


@pytest.fixture(scope="module")
def brondehach():
    trk = tk.load("brondehach")
    return trk, rl.min_curvature(trk)


def _menger_energy(x, y):
    """integral of kappa^2 ds of a closed polyline, curvature from the circle through
    each point and its neighbours (independent of the module's spline)."""
    p = np.stack([x, y], 1)
    a, c = np.roll(p, 1, 0), np.roll(p, -1, 0)
    la = np.linalg.norm(p - a, axis=1)
    lc = np.linalg.norm(c - p, axis=1)
    lac = np.linalg.norm(c - a, axis=1)
    cross = (p - a)[:, 0] * (c - p)[:, 1] - (p - a)[:, 1] * (c - p)[:, 0]
    kappa = 2.0 * cross / (la * lc * lac)
    return float(np.sum(kappa**2 * 0.5 * (la + lc)))


def _densify(x, y, step):
    """Points every ``step`` metres along the closed polyline through (x, y)."""
    p = np.stack([x, y], 1)
    e = np.roll(p, -1, 0) - p
    k = np.maximum(np.ceil(np.linalg.norm(e, axis=1) / step).astype(int), 1)
    t = np.concatenate([np.arange(m) / m for m in k])
    i = np.repeat(np.arange(len(p)), k)
    return p[i] + t[:, None] * e[i]


def _lateral(trk, q):
    """Signed offset (+ left) and centre-line s of points q [M, 2] from the centre
    polyline, by brute force over the nearest samples' segments."""
    cx, cy = np.asarray(trk.x, np.float64), np.asarray(trk.y, np.float64)
    n = cx.size
    ds = float(trk.length) / n
    near = cKDTree(np.stack([cx, cy], 1)).query(q, k=4)[1]
    best_d2 = np.full(len(q), np.inf)
    d_out, s_out = np.zeros(len(q)), np.zeros(len(q))
    for col in range(near.shape[1]):
        for shift in (-1, 0):
            i = (near[:, col] + shift) % n
            j = (i + 1) % n
            ex, ey = cx[j] - cx[i], cy[j] - cy[i]
            px, py = q[:, 0] - cx[i], q[:, 1] - cy[i]
            t = np.clip((px * ex + py * ey) / (ex * ex + ey * ey), 0.0, 1.0)
            rx, ry = px - t * ex, py - t * ey
            d2 = rx * rx + ry * ry
            sign = np.sign(ex * py - ey * px)
            take = d2 < best_d2
            best_d2 = np.where(take, d2, best_d2)
            d_out = np.where(take, sign * np.sqrt(d2), d_out)
            s_out = np.where(take, (i + t) * ds, s_out)
    return d_out, s_out


def test_circle_line_is_the_outer_circle_less_the_margin():
    # A closed curve of total turn 2 pi in the annulus has integral kappa^2 ds >=
    # (2 pi)^2 / L (Cauchy-Schwarz), equal for constant curvature: the longest circle,
    # the outer edge less the margin, R + 6 - M for a CCW circle of width 12 m.
    r_line = 100.0 + 6.0 - M
    line = rl.min_curvature(tk.circle(100.0, width=12.0))
    assert line.converged
    np.testing.assert_allclose(line.alpha, -(6.0 - M), atol=1e-4)
    np.testing.assert_allclose(np.hypot(line.x, line.y - 100.0), r_line, atol=1e-3)
    np.testing.assert_allclose(line.curvature, 1.0 / r_line, rtol=2e-3)
    assert line.length == pytest.approx(2.0 * math.pi * r_line, rel=1e-5)
    assert line.curvature_energy() == pytest.approx(2.0 * math.pi / r_line, rel=1e-3)


def test_line_is_straight_on_a_long_straight():
    trk = tk.stadium(300.0, 60.0, width=12.0)
    line = rl.min_curvature(trk)
    for start in (0.0, 300.0 + math.pi * 60.0):  # the two straights
        mid = (line.centre_s > start + 100.0) & (line.centre_s < start + 200.0)
        pts = np.stack([line.x[mid], line.y[mid]], 1)
        pts -= pts.mean(0)
        normal = np.linalg.svd(pts, full_matrices=False)[2][1]
        assert np.max(np.abs(pts @ normal)) < 2e-3  # [m] off the fitted line
        assert np.max(np.abs(line.curvature[mid])) < 1e-5
    # ... and it is not just the centre line: it uses the road in the bends.
    assert np.ptp(line.alpha) > 2.0


def test_stays_inside_the_edges_less_the_margin(brondehach):
    trk, line = brondehach
    xl, yl, xr, yr = (np.asarray(v, np.float64) for v in tk.edges(trk))
    edge = cKDTree(np.concatenate([_densify(xl, yl, 0.05), _densify(xr, yr, 0.05)]))
    r = line.resample(0.25)
    for q in (np.stack([line.x, line.y], 1), np.stack([r["x"], r["y"]], 1)):
        gap = edge.query(q)[0]  # distance to the nearest road edge
        assert gap.min() > M - 0.01, gap.min()
        d, s = _lateral(trk, q)  # and on the road, not beyond an edge
        w_l = np.interp(s, np.asarray(trk.s), np.asarray(trk.width_left))
        w_r = np.interp(s, np.asarray(trk.s), np.asarray(trk.width_right))
        assert np.all(d <= w_l - M + 0.01) and np.all(d >= -w_r + M - 0.01)
    assert np.all(line.alpha <= line.upper) and np.all(line.alpha >= line.lower)
    # It uses the whole corridor: both bounds are touched.
    assert np.isclose(line.alpha.max(), 6.5 - M) and np.isclose(
        line.alpha.min(), M - 6.5
    )


def test_brondehach_curvature_squared_below_the_centre_line(brondehach):
    trk, line = brondehach
    assert line.converged
    # The centre line's exact figure (piecewise-constant curvature of its pieces)
    # and the same polyline estimator on both lines.
    exact = float(np.sum(np.asarray(trk.curvature, np.float64) ** 2) * trk.spacing)
    centre = _menger_energy(
        np.asarray(trk.x, np.float64), np.asarray(trk.y, np.float64)
    )
    race = _menger_energy(line.x, line.y)
    assert centre == pytest.approx(exact, rel=0.02)
    assert race == pytest.approx(line.curvature_energy(), rel=0.02)
    assert centre / race > 1.7  # measured 1.86 (0.375 / 0.202 1/m)
    # One QP around the centre line (Heilmeier's) is worse than the iterated one.
    single = rl.min_curvature(trk, iterations=1)
    assert not single.converged
    assert (
        rl.objective(line) < rl.objective(single) < rl.objective(0.0 * line.alpha, trk)
    )


def test_closed_at_the_start_line(brondehach):
    trk, line = brondehach
    # The seam is not special: no larger jump across it than anywhere else...
    for v in (line.alpha, line.curvature):
        assert abs(v[0] - v[-1]) <= 1.01 * np.max(np.abs(np.diff(v)))
    dh = np.angle(np.exp(1j * np.diff(line.heading, append=line.heading[0])))
    assert abs(dh[-1]) <= 1.01 * np.max(np.abs(dh[:-1]))
    gap = math.hypot(line.x[0] - line.x[-1], line.y[0] - line.y[-1])
    assert gap == pytest.approx(line.length - line.s[-1], rel=1e-3)
    # ... and cutting the loop elsewhere gives the same line.
    a = rl.to_numpy64(trk)
    k = 1234
    rolled = {key: (np.roll(v, -k) if np.ndim(v) else v) for key, v in a.items()}
    rolled["s"] = a["s"]
    other = rl.min_curvature(rolled)
    np.testing.assert_allclose(other.alpha, np.roll(line.alpha, -k), atol=1e-6)
    assert other.length == pytest.approx(line.length, rel=1e-9)
    # Resampling runs through s = 0 smoothly.
    r = line.resample(1.0)
    step = np.hypot(
        np.diff(r["x"], append=r["x"][0]), np.diff(r["y"], append=r["y"][0])
    )
    np.testing.assert_allclose(step, r["length"] / r["x"].size, rtol=1e-3)


def test_finish_crossing_of_the_centre_lines_3900_m(brondehach):
    trk, line = brondehach
    # Independently: dense points of the line, projected on the centre polyline.
    r = line.resample(0.02)
    near = np.abs(r["s"] - line.s_at_centre(3900.0)) < 30.0
    q = np.stack([r["x"][near], r["y"][near]], 1)
    _, s = _lateral(trk, q)
    k = np.flatnonzero((s[:-1] < 3900.0) & (s[1:] >= 3900.0))
    assert k.size == 1
    f = (3900.0 - s[k[0]]) / (s[k[0] + 1] - s[k[0]])
    s_line = r["s"][near][k[0]] + f * (r["s"][1] - r["s"][0])
    assert line.s_at_centre(3900.0) == pytest.approx(s_line, abs=0.05)
    s0 = line.s_at_centre(0.0)  # the start: sample 0, up to the normal's tilt
    assert min(s0, line.length - s0) < 0.05
    lap = line.lap_distance()  # start (centre s = 0) to finish (3900 m)
    assert lap == pytest.approx((s_line - s0) % line.length, abs=0.05)
    assert 3850.0 < lap < 3900.0  # measured 3875.2 m: the line cuts the corners


def test_curvature_against_arc_length_and_as_a_track(brondehach):
    trk, line = brondehach
    r = line.resample(2.0)
    assert set(r) >= {"s", "x", "y", "heading", "curvature", "alpha", "centre_s"}
    assert np.allclose(np.diff(r["s"]), r["length"] / r["s"].size)
    # curvature = d heading / ds along the resampled line
    dh = np.diff(np.unwrap(np.append(r["heading"], r["heading"][0])))
    k_mid = 0.5 * (r["curvature"] + np.roll(r["curvature"], -1))
    np.testing.assert_allclose(dh / np.diff(r["s"])[0], k_mid, atol=2e-4)
    assert np.sum(dh) == pytest.approx(-2.0 * math.pi, abs=1e-6)  # clockwise
    as_trk = line.as_track(trk)
    assert isinstance(as_trk, tk.Track) and as_trk.length == pytest.approx(line.length)
    assert float(np.min(as_trk.width_left)) == pytest.approx(M, abs=0.05)


def test_figure_eight_crossing_itself():
    # Left 270 deg, a straight through the crossing, right 270 deg, a straight back.
    w = (6.0, 6.0)
    pieces = [
        tk.Piece(1.5 * math.pi * 50.0, 1.0 / 50.0, w),
        tk.Piece(100.0, 0.0, w),
        tk.Piece(1.5 * math.pi * 50.0, -1.0 / 50.0, w),
        tk.Piece(100.0, 0.0, w),
    ]
    trk = tk.from_pieces(pieces, name="eight")
    assert tk.crossings(trk).shape == (1, 2)
    line = rl.min_curvature(trk)
    assert line.converged
    assert np.all(line.alpha <= line.upper) and np.all(line.alpha >= line.lower)
    a = rl.to_numpy64(trk)
    assert line.curvature_energy() < 0.9 * rl.curvature_energy(a["x"], a["y"])
    turn = np.sum(np.diff(np.unwrap(np.append(line.heading, line.heading[0]))))
    assert abs(turn) < 1e-6  # net turn 0, as the track's
    assert tk.crossings(line.as_track(trk)).shape == (1, 2)


def test_tumftm_csv():
    trk = tk.load(shared_file("tumftm", "BrandsHatch.csv"))
    line = rl.min_curvature(trk, margin=1.0)
    assert line.converged and np.all(line.alpha <= line.upper + 1e-12)
    a = rl.to_numpy64(trk)
    assert rl.curvature_energy(a["x"], a["y"]) / line.curvature_energy() > 1.3


@pytest.mark.parametrize(
    "margin, why",
    [
        (6.5, "leave no room.*half the road's width"),  # brondehach: 13 m wide
        (7.0, "leave no room"),
        ((3.0, 10.0), "leave no room"),
        (-0.1, r"margin \(left\) must be a number >= 0"),
        (float("nan"), "must be a number"),
        ((1.0, 2.0, 3.0), r"\(left, right\)"),
    ],
)
def test_bad_margin_is_a_clear_error(margin, why):
    trk = tk.circle(100.0, width=13.0)
    with pytest.raises(rl.RaceLineError, match=why):
        rl.min_curvature(trk, margin=margin)
    assert issubclass(rl.RaceLineError, ValueError)


def test_a_narrow_corridor_still_solves():
    line = rl.min_curvature(tk.stadium(100.0, 40.0, width=13.0), margin=6.4)
    assert np.all(np.abs(line.alpha) <= 0.1 + 1e-12)


@pytest.mark.parametrize("n", [20, 200])  # sparse LU, then banded Cholesky
def test_box_qp_matches_bounded_least_squares(n):
    rng = np.random.default_rng(n)
    i = np.arange(n)
    a = sp.csr_matrix(
        (
            np.concatenate(
                [rng.normal(size=n), 3 + rng.normal(size=n), rng.normal(size=n)]
            ),
            (np.concatenate([i, i, i]), np.concatenate([(i - 1) % n, i, (i + 1) % n])),
        ),
        shape=(n, n),
    )
    b = rng.normal(size=n) * 5.0
    lb, ub = -np.ones(n), rng.uniform(0.1, 2.0, n)
    x = rl.box_qp((a.T @ a).tocsc(), a.T @ b, lb, ub)
    ref = lsq_linear(a.toarray(), -b, bounds=(lb, ub), method="bvls", tol=1e-14)
    assert np.any(np.isclose(ref.x, lb)) and np.any(np.isclose(ref.x, ub))
    np.testing.assert_allclose(x, ref.x, atol=1e-6)


def test_torcs_figure_eight_wheel_2():
    path = Path("/usr/share/games/torcs/tracks/road/wheel-2/wheel-2.xml")
    if not path.exists():
        pytest.skip(f"TORCS's wheel-2 not installed ({path})")
    trk = tk.load(path)
    line = rl.min_curvature(trk)
    assert line.converged
    assert np.all(line.alpha <= line.upper) and np.all(line.alpha >= line.lower)
    a = rl.to_numpy64(trk)
    assert rl.curvature_energy(a["x"], a["y"]) / line.curvature_energy() > 1.5  # 1.83
