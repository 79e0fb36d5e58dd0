"""The 17-ray lidar: analytic cases and a brute force over all edge segments."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import lidar as li
from a4wd_jax import track as tk
from tests.conftest import shared_file
from tests.test_track import WHEEL_2

SCAN = jax.jit(jax.vmap(li.scan_checked, in_axes=(None, 0, 0, 0, 0)))  # box method
FAST = jax.jit(jax.vmap(li.scan, in_axes=(None, 0, 0, 0, 0)))  # what the env runs
IMPLS = ["box", "fast"]


def scan_with(impl, *args):
    """(distances, certified) of the box method, or of `scan` (exact by construction,
    so certified everywhere)."""
    if impl == "box":
        return SCAN(*args)
    dist = FAST(*args)
    return dist, jnp.ones(dist.shape, bool)


PROJECT = jax.jit(jax.vmap(tk.project, in_axes=(None, 0, 0, 0)))


def brute(trk, x, y, yaw, keep=None):
    """First crossing of each ray with ALL edge segments (or those where keep), f64.

    keep: optional [N] bools, per segment i -> i + 1 of both edges.
    """
    xl, yl, xr, yr = (np.asarray(a, np.float64) for a in tk.edges(trk))
    a = np.concatenate([np.stack([xl, yl], 1), np.stack([xr, yr], 1)])
    b = np.concatenate([np.roll(a[: len(xl)], -1, 0), np.roll(a[len(xl) :], -1, 0)])
    if keep is not None:
        a, b = a[np.tile(keep, 2)], b[np.tile(keep, 2)]
    e, w = b - a, a - np.array([x, y])
    out = []
    for ang in yaw + li.RAY_ANGLES:
        r = np.array([math.cos(ang), math.sin(ang)])
        den = r[0] * e[:, 1] - r[1] * e[:, 0]
        with np.errstate(all="ignore"):
            t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / den
            lam = (w[:, 0] * r[1] - w[:, 1] * r[0]) / den
        ok = (np.abs(den) > 1e-12) & (t >= 0) & (lam >= 0) & (lam <= 1)
        out.append(min(t[ok].min() if ok.any() else 300.0, 300.0))
    return np.array(out)


def test_ray_layout():
    assert li.RAY_ANGLES.shape == (17,)
    np.testing.assert_allclose(np.degrees(np.diff(li.RAY_ANGLES)), 11.25)
    assert li.RAY_ANGLES[0] == -math.pi / 2 and li.RAY_ANGLES[8] == 0.0


@pytest.mark.parametrize("impl", IMPLS)
def test_analytic_straight_and_circle(impl):
    # Straight: the first straight of a long stadium, along +x, edges at y = +-6.
    trk = tk.stadium(600.0, 60.0)
    x = jnp.array([100.0, 100.0, 100.0])
    y = jnp.array([0.0, 2.0, -7.0])  # centre, left of centre, off the road right
    yaw = jnp.zeros(3)
    dist, ok = scan_with(impl, trk, x, y, yaw, x)
    dist, ok = np.asarray(dist), np.asarray(ok)
    assert ok.all()
    a = li.RAY_ANGLES
    side = np.abs(np.sin(a)) > 1e-6
    # From the centre: 6 / |sin| to the edge on the ray's side, capped at 300.
    want = np.where(side, np.minimum(6.0 / np.maximum(np.abs(np.sin(a)), 1e-9), 300), 0)
    ahead = ~side  # the straight-ahead ray runs to the bend 500 m away: capped
    np.testing.assert_allclose(dist[0][side], want[side], atol=2e-3)
    assert dist[0][ahead] == 300.0
    # 2 m left of centre: left rays 4 / sin, right rays 8 / |sin|.
    sin = np.where(side, np.sin(a), 1.0)
    want1 = np.where(a > 0, 4.0 / sin, -8.0 / sin)
    np.testing.assert_allclose(dist[1][side], np.minimum(want1, 300)[side], atol=2e-3)
    # Off the road 1 m right of the right edge: left rays enter at 1 / sin.
    left = a > 1e-6
    np.testing.assert_allclose(dist[2][left], 1.0 / np.sin(a[left]), atol=2e-3)
    assert np.all(dist[2][a < -1e-6] == 300.0)

    # Circle R = 100 (centre (0, 100)), car on the centre line at the origin facing
    # +x: the straight-ahead ray hits the outer edge (R + 6) at sqrt(106^2 - 100^2).
    trk = tk.circle(100.0, spacing=0.5)
    dist, ok = scan_with(impl, trk, *(jnp.zeros(1),) * 4)
    dist = np.asarray(dist)[0]
    assert np.asarray(ok).all()
    # The polylines' chords sit inside the arcs by R (1 - cos(dphi / 2)) < 1 mm.
    assert abs(dist[8] - math.sqrt(106.0**2 - 100.0**2)) < 0.02
    # The left ray (+90 deg) points at the centre: inner edge at 6 m.
    assert abs(dist[16] - 6.0) < 1e-3
    # The right ray points away from the centre: outer edge at 6 m.
    assert abs(dist[0] - 6.0) < 1e-3


@pytest.mark.parametrize("impl", IMPLS)
def test_matches_brute_force_on_brondehach(impl):
    trk = tk.load("brondehach")
    rng = np.random.default_rng(3)
    n = 160
    s0 = rng.uniform(0.0, float(trk.length), n)
    s0[:20] = rng.uniform(-15.0, 15.0, 20) % float(trk.length)  # start line
    d0 = rng.uniform(-6.5, 6.5, n)  # on the road
    h = np.asarray(tk.interp(trk, trk.heading, s0 - 0.5))
    x = np.asarray(tk.interp(trk, trk.x, s0)) - np.sin(h) * d0
    y = np.asarray(tk.interp(trk, trk.y, s0)) + np.cos(h) * d0
    yaw = h + rng.normal(0.0, 0.6, n)
    yaw[-10:] += math.pi  # some cars facing backwards
    s, _, _ = jax.vmap(tk.project, in_axes=(None, 0, 0, 0))(trk, x, y, s0)
    dist, ok = scan_with(impl, trk, x, y, yaw, s)
    dist = np.asarray(dist)
    assert np.asarray(ok).mean() > 0.999
    want = np.stack([brute(trk, x[i], y[i], yaw[i]) for i in range(n)])
    assert np.abs(dist - want).max() < 0.05
    assert np.all((dist >= 0.0) & (dist <= 300.0))


@pytest.mark.parametrize("impl", IMPLS)
def test_off_road_entry_near_the_road(impl):
    # Just off the road (|track_pos| up to 1.2), rays that cross the nearby road.
    trk = tk.load("brondehach")
    rng = np.random.default_rng(4)
    n = 60
    s0 = rng.uniform(0.0, float(trk.length), n)
    d0 = rng.choice([-1.0, 1.0], n) * rng.uniform(6.6, 7.8, n)
    h = np.asarray(tk.interp(trk, trk.heading, s0 - 0.5))
    x = np.asarray(tk.interp(trk, trk.x, s0)) - np.sin(h) * d0
    y = np.asarray(tk.interp(trk, trk.y, s0)) + np.cos(h) * d0
    # Face the road: the rays on the road side enter it.
    yaw = h - np.sign(d0) * math.pi / 2 + rng.normal(0.0, 0.3, n)
    dist, ok = scan_with(impl, trk, x, y, yaw, s0)
    dist = np.asarray(dist)
    for i in range(n):
        want = brute(trk, x[i], y[i], yaw[i])
        centre = slice(4, 13)  # rays within 45 deg of the road's normal
        np.testing.assert_allclose(dist[i, centre], want[centre], atol=0.05)


@pytest.mark.parametrize("impl", IMPLS)
def test_window_across_the_start_line_with_a_padded_last_chunk(impl):
    # A 1000 m circle: 1000 samples, so the last of 32 chunks of 32 segments is padded
    # by 24. From the centre the straight-ahead ray meets the inner edge (R - 6 m away)
    # at the sample it points to; at 440 and 445 samples of arc across s = 0 that
    # sample is inside the window (448) and must be seen.
    r = 1000.0 / (2.0 * math.pi)
    trk = tk.circle(r)
    assert trk.n == 1000
    cases = [(980, 420), (20, 575), (500, 940)]  # (car's sample, sample hit)
    yaw = jnp.array([(hit + 0.5) / r - math.pi / 2 for _, hit in cases])
    hint = jnp.array([i0 + 0.5 for i0, _ in cases])
    zeros = jnp.zeros(len(cases))
    dist, ok = scan_with(impl, trk, zeros, zeros + r, yaw, hint)
    assert np.asarray(ok)[:, 8].all()
    np.testing.assert_allclose(np.asarray(dist)[:, 8], r - 6.0, atol=2e-3)


def arc_lag(trk, s):
    """[N] periodic arc distance [m] from s to each sample."""
    ds = np.asarray(trk.s, np.float64) - s
    L = float(trk.length)
    return np.abs((ds + L / 2) % L - L / 2)


@pytest.mark.parametrize("impl", IMPLS)
def test_window_is_exact_in_arc_length(impl):
    # From the middle of a circle every ray meets the inner edge 94 m away, at the
    # sample its direction points to: only the rays whose hit lies within `window`
    # samples of the car's sample may see it, wherever the car sits in its chunk.
    trk = tk.circle(100.0)
    window, n = 40, 256
    rng = np.random.default_rng(7)
    i0 = rng.integers(0, trk.n, n)
    hint = (i0 + 0.5) * float(trk.spacing)
    yaw = rng.uniform(-math.pi, math.pi, n)
    fn = li.scan_checked if impl == "box" else li.scan
    scan = jax.jit(
        jax.vmap(lambda *a: fn(*a, window=window), in_axes=(None, 0, 0, 0, 0))
    )
    out = scan(trk, jnp.zeros(n), jnp.full(n, 100.0), jnp.asarray(yaw), hint)
    dist, ok = out if impl == "box" else (out, jnp.ones(out.shape, bool))
    dist, ok = np.asarray(dist), np.asarray(ok)
    assert ok.mean() > 0.95
    seen = 0
    for k in range(n):
        lag = (np.arange(trk.n) - i0[k]) % trk.n
        keep = (lag <= window) | (lag >= trk.n - window)
        want = brute(trk, 0.0, 100.0, yaw[k], keep)
        np.testing.assert_allclose(dist[k][ok[k]], want[ok[k]], atol=0.05)
        seen += np.sum(want < 300.0)
    assert 0 < seen < 0.5 * n * 17  # some rays see the edge, most do not


def figure_eight(radius=150.0):
    """Along +x, 270 deg left, straight down across the start at x = 75, 270 deg right.

    The passes cross at s = 75 and s = 375 + 1.5 pi R, 1007 m apart both ways round.
    """
    arc = 1.5 * math.pi * radius
    pieces = [tk.Piece(225.0), tk.Piece(arc, 1 / radius), tk.Piece(2 * radius)]
    pieces += [tk.Piece(arc, -1 / radius), tk.Piece(75.0)]
    return tk.from_pieces(pieces, name="figure-eight")


def _check_crossing(trk, along, lateral, seed, impl):
    """Poses near the crossing on both passes read only their own pass's edges."""
    ((s_a, s_b),) = tk.crossings(trk)
    L = float(trk.length)
    gap = min(s_b - s_a, L - (s_b - s_a))
    rng = np.random.default_rng(seed)
    s0 = np.array([c + u for c in (s_a, s_b) for u in along for _ in lateral]) % L
    d0 = np.tile(lateral, 2 * len(along))
    h = np.asarray(tk.interp(trk, trk.heading, s0 - 0.5))
    x = np.asarray(tk.interp(trk, trk.x, s0)) - np.sin(h) * d0
    y = np.asarray(tk.interp(trk, trk.y, s0)) + np.cos(h) * d0
    yaw = h + rng.normal(0.0, 0.4, s0.size)
    s, _, _ = PROJECT(trk, x, y, s0)
    np.testing.assert_allclose((np.asarray(s) - s0 + L / 2) % L - L / 2, 0, atol=0.5)
    dist, ok = scan_with(impl, trk, x, y, yaw, s)
    dist, ok = np.asarray(dist), np.asarray(ok)
    assert ok.all()
    blocked = 0
    for k in range(s0.size):
        own = arc_lag(trk, s0[k]) < gap / 2  # the car's own pass
        want = brute(trk, x[k], y[k], yaw[k], own)
        np.testing.assert_allclose(dist[k], want, atol=0.05)
        blocked += np.sum(brute(trk, x[k], y[k], yaw[k]) < want - 1.0)
    return blocked


@pytest.mark.parametrize("impl", IMPLS)
def test_figure_eight_crossing_does_not_block_the_rays(impl):
    trk = figure_eight()
    along = [-250.0, -120.0, -40.0, -8.0, 0.0, 6.0, 40.0]
    blocked = _check_crossing(trk, along, [-4.5, 0.0, 3.5], seed=8, impl=impl)
    assert blocked > 30  # the other pass's edges would have cut these rays short
    # On the crossing, looking ahead along +x: the outer edge of the left turn
    # (centre (225, 150), radius 156) at 150 + sqrt(156^2 - 150^2) m; a lidar that
    # looked at the whole track would stop at the other pass's edge, x = 81.
    ahead = math.sqrt(156.0**2 - 150.0**2) + 150.0
    args = (trk, jnp.array([75.0]), jnp.zeros(1), jnp.zeros(1), jnp.array([75.0]))
    assert abs(float(scan_with(impl, trk, *args[1:])[0][0, 8]) - ahead) < 0.02
    whole = jax.jit(
        jax.vmap(lambda *a: li.scan(*a, window=trk.n // 2), in_axes=(None, 0, 0, 0, 0))
    )
    assert abs(float(whole(*args)[0, 8]) - 6.0) < 1e-3


@pytest.mark.parametrize("impl", IMPLS)
def test_wheel_2_crossing_does_not_block_the_rays(impl):
    if not WHEEL_2.exists():
        pytest.skip(
            f"TORCS's wheel-2 not installed ({WHEEL_2}; `apt-get install torcs-data`)"
        )
    trk = tk.load(WHEEL_2)
    blocked = _check_crossing(
        trk, [-60.0, -15.0, 0.0, 10.0], [-4.0, 0.0, 4.0], seed=9, impl=impl
    )
    assert blocked > 10


# ------------------------------------------------------------------------------------
# Within a millimetre of a brute force on dense grids of poses

# The pose is float32 (as in the env): the ray's direction yaw + angle is known to
# about 2 ulp of pi (2.4e-7 rad), and a hit at distance t on an edge met at incidence
# theta moves by t cot(theta) per radian of direction. So the brute force (float64, on
# the float32 pose and edges) and the scan may differ by that much beyond 1 mm; for
# rays that graze an edge (cot large) it is the input's own uncertainty.
DIRECTION_ULP = 2.4e-7  # [rad]


def brute_hits(trk, x, y, yaw, keep=None):
    """Per ray, (distance capped at 300, sin of the incidence at the hit), float64."""
    xl, yl, xr, yr = (np.asarray(a, np.float64) for a in tk.edges(trk))
    a = np.concatenate([np.stack([xl, yl], 1), np.stack([xr, yr], 1)])
    b = np.concatenate([np.roll(a[: len(xl)], -1, 0), np.roll(a[len(xl) :], -1, 0)])
    if keep is not None:
        a, b = a[np.tile(keep, 2)], b[np.tile(keep, 2)]
    e, w = b - a, a - np.array([x, y])
    ang = yaw + li.RAY_ANGLES
    r = np.stack([np.cos(ang), np.sin(ang)], 1)[:, None, :]  # [17, 1, 2]
    den = r[..., 0] * e[:, 1] - r[..., 1] * e[:, 0]
    with np.errstate(all="ignore"):
        t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / den
        lam = (w[:, 0] * r[..., 1] - w[:, 1] * r[..., 0]) / den
    ok = (np.abs(den) > 1e-12) & (t >= 0) & (lam >= 0) & (lam <= 1)
    t = np.where(ok, t, np.inf)
    j = t.argmin(1)
    dist = np.minimum(t[np.arange(17), j], 300.0)
    sin = np.abs(den[np.arange(17), j]) / np.linalg.norm(e[j], axis=1)
    return dist, np.where(dist < 300.0, sin, 1.0)


def grid_poses(trk, s0, track_pos, yaw_offsets):
    """Cars at arc lengths s0 and track positions (1 = the left edge), each yaw."""
    s0, tp, dy = (a.ravel() for a in np.meshgrid(s0, track_pos, yaw_offsets))
    s0 = s0 % float(trk.length)
    wl = np.asarray(tk.interp(trk, trk.width_left, s0))
    wr = np.asarray(tk.interp(trk, trk.width_right, s0))
    d0 = np.where(tp > 0, tp * wl, tp * wr)
    h = np.asarray(tk.interp(trk, trk.heading, s0))
    x = np.asarray(tk.interp(trk, trk.x, s0)) - np.sin(h) * d0
    y = np.asarray(tk.interp(trk, trk.y, s0)) + np.cos(h) * d0
    f32 = [np.asarray(a, np.float32) for a in (x, y, h + dy)]
    s, _, _ = PROJECT(trk, *f32[:2], jnp.asarray(s0, jnp.float32))
    return (*f32, np.asarray(s))


def check_grid(trk, poses, window=li.WINDOW):
    x, y, yaw, s = poses
    dist, ok = SCAN(trk, x, y, yaw, s)
    dist, ok = np.asarray(dist, np.float64), np.asarray(ok)
    fast = np.asarray(FAST(trk, x, y, yaw, s), np.float64)
    i0 = np.floor(np.mod(s, float(trk.length)) / float(trk.spacing)).astype(int) % trk.n
    long = grazing = 0
    for k in range(len(x)):
        keep = None
        if 2 * window + 1 < trk.n:  # the segments the scan may meet (module doc, 2.)
            lag = (np.arange(trk.n) - i0[k]) % trk.n
            keep = (lag <= window) | (lag >= trk.n - window)
        want, sin = brute_hits(trk, *(float(v) for v in (x[k], y[k], yaw[k])), keep)
        cot = np.sqrt(np.maximum(1.0 - sin**2, 0.0)) / np.maximum(sin, 1e-9)
        tol = 1e-3 + DIRECTION_ULP * want * cot
        bad = (np.abs(dist[k] - want) > tol) | (np.abs(fast[k] - want) > tol)
        assert not bad.any(), (
            k,
            x[k],
            y[k],
            yaw[k],
            s[k],
            dist[k][bad],
            fast[k][bad],
            want[bad],
            ok[k][bad],
        )
        long += np.sum((want > 200.0) & (want < 300.0))
        grazing += np.sum(sin < 0.05)
    return long, grazing, int((~ok).sum())


def test_dense_grid_on_brondehach_within_a_millimetre():
    trk = tk.load("brondehach")
    # Every 59 m round the lap and densely across s = 0; across the road, next to its
    # edges (a car exactly on an edge is a tie) and beyond them to the off-track limit
    # (|track_pos| 1.2); along the road, turned, backwards.
    s0 = np.arange(0.0, float(trk.length), 59.0)
    s0 = np.concatenate([s0, np.arange(-6.0, 7.0, 1.5)])
    tp = np.array([-1.2, -0.99, -0.5, 0.0, 0.98, 1.2])
    dy = np.array([0.0, 0.05, -0.25, 0.6, math.pi])
    long, grazing, _ = check_grid(trk, grid_poses(trk, s0, tp, dy))
    assert long > 300 and grazing > 300  # the grid has long rays and grazing rays


def test_dense_grid_on_a_tumftm_polyline_track_within_a_millimetre():
    trk = tk.load(shared_file("tumftm", "BrandsHatch.csv"))
    s0 = np.arange(0.0, float(trk.length), 47.0)
    tp = np.array([-1.2, -0.5, 0.0, 0.6, 1.1])
    dy = np.array([0.0, -0.12, 0.4, math.pi - 0.1])
    long, grazing, _ = check_grid(trk, grid_poses(trk, s0, tp, dy))
    assert long > 50 and grazing > 50


def test_dense_grid_on_the_figure_eight_within_a_millimetre():
    trk = figure_eight()
    s0 = np.arange(0.0, float(trk.length), 23.0)
    tp = np.array([-1.2, -0.6, 0.0, 0.7, 1.2])
    dy = np.array([0.0, 0.3, -0.7, math.pi])
    check_grid(trk, grid_poses(trk, s0, tp, dy))


# ------------------------------------------------------------------------------------
# The batched scan's passes (module doc, 4.)


def random_poses(trk, n, seed):
    """n cars on and next to the road (|track_pos| <= 1.2), any heading."""
    rng = np.random.default_rng(seed)
    return grid_poses(
        trk,
        rng.uniform(0.0, float(trk.length), n),
        rng.uniform(-1.2, 1.2, 1),
        rng.normal(0.0, 0.8, 1),
    )


def test_every_pass_of_the_batched_scan_reads_the_same_as_a_brute_force():
    trk = tk.load("brondehach")
    rng = np.random.default_rng(11)
    n = 256
    s0 = rng.uniform(0.0, float(trk.length), n)
    tp = rng.uniform(-1.2, 1.2, n)
    poses = [np.empty(n, np.float32) for _ in range(4)]
    for k in range(n):  # one pose per (s0, track_pos, heading) draw
        one = grid_poses(trk, s0[k : k + 1], tp[k : k + 1], rng.normal(0, 0.8, 1))
        for a, b in zip(poses, one, strict=True):
            a[k] = b[0]
    x, y, yaw, s = (jnp.asarray(a) for a in poses)
    batch = jax.jit(li.scan_batch, static_argnames=("capacity", "candidates"))
    # Defaults; tiny batches for the passes that redo rays (several loop rounds);
    # one candidate box for the box method, so that the brute force answers many.
    runs = [{}, dict(capacity=(7, 3)), dict(candidates=1)]
    outs = [batch(trk, x, y, yaw, s, **kw) for kw in runs]
    levels = [np.bincount(np.asarray(lv).ravel(), minlength=3) for _, lv in outs]
    assert levels[0][0] > 0.8 * n * 17 and levels[0][1] > 0  # fast pass, box method
    assert levels[2][2] > 20  # the brute force
    i0 = np.floor(np.mod(s, float(trk.length)) / float(trk.spacing)).astype(int)
    for k in range(n):
        lag = (np.arange(trk.n) - i0[k]) % trk.n
        keep = (lag <= li.WINDOW) | (lag >= trk.n - li.WINDOW)
        want, sin = brute_hits(trk, *(float(v[k]) for v in (x, y, yaw)), keep)
        cot = np.sqrt(np.maximum(1.0 - sin**2, 0.0)) / np.maximum(sin, 1e-9)
        tol = 1e-3 + DIRECTION_ULP * want * cot
        for (dist, _), kw in zip(outs, runs, strict=True):
            got = np.asarray(dist[k], np.float64)
            assert np.all(np.abs(got - want) <= tol), (kw, k, got, want)


def test_scan_of_one_car_is_the_batched_scan():
    trk = tk.load("brondehach")
    x, y, yaw, s = random_poses(trk, 1, seed=12)
    many = [jnp.asarray(np.repeat(a, 3)) for a in (x, y, yaw, s)]
    one = jax.jit(li.scan)(trk, *(jnp.asarray(a[0]) for a in (x, y, yaw, s)))
    batched = np.asarray(FAST(trk, *many))
    np.testing.assert_array_equal(np.asarray(one), batched[0])
    # A batch of tracks (here one track, moved by (dx, 0) per car) scans per car.
    dx = jnp.array([0.0, 50.0, -20.0])
    moved = jax.tree.map(lambda a: jnp.stack([a] * 3), trk)
    moved = dataclasses.replace(moved, x=moved.x + dx[:, None])
    per_track = jax.jit(jax.vmap(li.scan))(moved, many[0] + dx, *many[1:])
    np.testing.assert_allclose(np.asarray(per_track), batched, atol=2e-3)


def test_a_batch_of_scans_is_traced_once_per_shape(monkeypatch):
    """Two programs that scan the same batch share one trace of `scan_batch` (JAX's
    trace cache); a new batch size is traced anew."""
    trk = tk.load("brondehach")
    calls = []
    original = li.scan_batch

    def counting(track, x, *args, **kwargs):
        calls.append(x.shape)
        return original(track, x, *args, **kwargs)

    monkeypatch.setattr(li, "scan_batch", counting)
    poses = [jnp.asarray(a) for a in random_poses(trk, 1, seed=13)]
    many = [jnp.repeat(a, 5) for a in poses]
    # A static configuration no other test uses (``near`` one wider than the
    # default): its op, and so its trace cache, is new here whatever ran before in
    # this process (the suite traces the default op at these batch sizes elsewhere).
    near = li.NEAR + 1
    one = functools.partial(li.scan, near=near)
    scans = jax.vmap(one, in_axes=(None, 0, 0, 0, 0))
    jax.make_jaxpr(lambda *a: scans(trk, *a).sum())(*many)
    after_first = list(calls)
    jax.make_jaxpr(lambda *a: scans(trk, *a) * 2.0)(*many)
    assert (5,) in after_first and calls == after_first  # the second program: cached
    jax.make_jaxpr(lambda *a: scans(trk, *a))(*(jnp.repeat(a, 7) for a in poses))
    assert calls[len(after_first) :] == [(7,)]


def test_scan_under_a_vmapped_cond_with_a_batched_predicate():
    # lax.cond batches every operand (constants of the branches included) when its
    # predicate is batched; the scan's custom_vmap must still work there.
    trk = tk.load("brondehach")
    x, y, yaw, s = (jnp.asarray(a) for a in random_poses(trk, 4, seed=13))

    def rays(x, y, yaw, s):
        return jax.lax.cond(
            x > 1e9,
            lambda *a: jnp.zeros(17),
            lambda *a: li.scan(trk, *a),
            x,
            y,
            yaw,
            s,
        )

    got = jax.jit(jax.vmap(rays))(x, y, yaw, s)
    # (another compiled program may round a multiply-add differently: 1 ulp)
    want = np.asarray(FAST(trk, x, y, yaw, s))
    np.testing.assert_allclose(np.asarray(got), want, rtol=2e-7, atol=0)


def test_patch_redoes_only_the_rays_asked_in_batches():
    values = jnp.arange(10.0)
    todo = jnp.array([1, 0, 1, 1, 0, 1, 1, 0, 1, 1], bool)
    out, unsure = li._patch(
        values, todo, lambda v: (-v, v < 5.0), (values,), capacity=3
    )
    np.testing.assert_array_equal(
        out, np.where(todo, -np.arange(10.0), np.arange(10.0))
    )
    np.testing.assert_array_equal(unsure, todo & (np.arange(10) >= 5))


@pytest.mark.parametrize(
    "n, size, share",
    [(34816, 2176, 0.06), (1000, 64, 0.5), (70, 8, 0.0), (70, 100, 0.3), (33, 5, 1.0)],
)
def test_first_true_is_nonzero_with_a_size(n, size, share):
    # The patches' gather of the rays to redo, against jnp.nonzero's own answer:
    # fewer True entries than the size (the rest filled with n), more (the first
    # ones in order), none and all.
    mask = np.random.default_rng(n).random(n) < share
    got = jax.jit(li._first_true, static_argnums=1)(jnp.asarray(mask), size)
    want = np.flatnonzero(mask)[:size]
    want = np.concatenate([want, np.full(size - len(want), n)])
    np.testing.assert_array_equal(np.asarray(got), want)


def test_scan_derivatives_match_the_straight_road():
    # On the stadium's straight (edges y = +-6, along +x) a left ray at angle a + yaw
    # from (x, y) reads (6 - y) / sin(a + yaw): d/dy = -1 / sin, d/dyaw = -(6 - y)
    # cos / sin^2, d/dx = 0.
    trk = tk.stadium(600.0, 60.0)
    x, y, yaw = 100.0, 1.0, 0.1
    a = li.RAY_ANGLES + yaw
    left = (a > 0.3) & (a < 2.8)
    want_y = -1.0 / np.sin(a)
    want_yaw = -(6.0 - y) * np.cos(a) / np.sin(a) ** 2

    def rays(p):
        return li.scan(trk, p[0], p[1], p[2], p[0])

    jac = np.asarray(jax.jit(jax.jacfwd(rays))(jnp.array([x, y, yaw])))
    np.testing.assert_allclose(jac[left, 0], 0.0, atol=1e-4)
    np.testing.assert_allclose(jac[left, 1], want_y[left], rtol=1e-3)
    np.testing.assert_allclose(jac[left, 2], want_yaw[left], rtol=1e-3)
    # Reverse mode, batched: the gradient of a sum over cars is each car's row sum.
    poses = jnp.tile(jnp.array([x, y, yaw]), (2, 1))
    grad = jax.jit(jax.grad(lambda p: jax.vmap(rays)(p)[:, left].sum()))(poses)
    np.testing.assert_allclose(
        np.asarray(grad), np.tile(jac[left].sum(0), (2, 1)), rtol=1e-4
    )
