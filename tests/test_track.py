"""Track loaders, the shipped table and the Frenet projection."""

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import track as tk

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TORCS = SHARED / "torcs"
TUMFTM = SHARED / "tumftm"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(
            f"reference data {path} not found (the shared/ folder beside the repo)"
        )
    return path


def heading_turn(trk) -> float:
    h = np.asarray(trk.heading, np.float64)
    return float(np.sum(np.angle(np.exp(1j * (np.roll(h, -1) - h)))))


def test_brondehach_xml_length_closure_and_direction():
    b = tk.read_torcs(need(TORCS / "brondehach.xml"))
    assert b.length == pytest.approx(3919.31, rel=5e-4)
    assert len(b.pieces) == 1048 and b.n_segments == 91
    assert b.closure_distance < 0.5
    assert abs(math.degrees(b.closure_heading)) < 0.1
    assert b.total_turn == pytest.approx(-2 * math.pi, abs=1e-6)
    trk = tk.load(TORCS / "brondehach.xml")
    assert heading_turn(trk) == pytest.approx(-2 * math.pi, abs=1e-4)
    # The sampled loop closes: the closing chord is as long as the others.
    gap = math.hypot(float(trk.x[0] - trk.x[-1]), float(trk.y[0] - trk.y[-1]))
    assert abs(gap - float(trk.spacing)) < 0.01
    # Surfaces of SPEC §2, resolved through &default-surfaces; and the track file.
    assert b.surfaces["rroad"] == (1.1, 0.01)
    assert b.surfaces["road-grass-edge"] == (0.8, 0.015)
    assert b.surfaces["side-grass"] == (0.6, 0.15)
    assert b.surfaces["side-sand"] == (0.6, 0.3)
    assert set(np.unique(np.asarray(trk.friction_road))) == {np.float32(1.1)}
    assert np.all(np.asarray(trk.width_left) == 6.5)


def test_g_track_1_length():
    b = tk.read_torcs(need(TORCS / "g-track-1.xml"))
    assert b.length == pytest.approx(2057.56, rel=5e-4)
    assert b.closure_distance < 0.5
    assert abs(abs(b.total_turn) - 2 * math.pi) < 1e-5


def test_shipped_brondehach_matches_the_loader():
    ship = tk.load("brondehach")
    fresh = tk.load(need(TORCS / "brondehach.xml"))
    assert ship.name == "brondehach" and ship.n == fresh.n
    for key in tk.ARRAY_FIELDS:
        np.testing.assert_allclose(
            np.asarray(getattr(ship, key)), np.asarray(getattr(fresh, key)), atol=1e-4
        )
    assert float(ship.length) == pytest.approx(3919.31, rel=5e-4)
    assert (tk.DATA_DIR / "brondehach.json").is_file()


def test_tumftm_brands_hatch():
    path = need(TUMFTM / "BrandsHatch.csv")
    trk = tk.load(path)
    poly = tk.polyline_length(path)
    assert poly == pytest.approx(3904.5, abs=0.5)
    assert float(trk.length) == pytest.approx(poly, rel=5e-3)
    assert abs(abs(heading_turn(trk)) - 2 * math.pi) < 1e-3
    total = np.asarray(trk.width_left + trk.width_right)
    assert 7.4 < total.min() and total.max() < 12.1


def test_entity_dropped_without_surfaces_xml(tmp_path):
    src = need(TORCS / "brondehach.xml")
    (tmp_path / "t.xml").write_text(src.read_text())
    b = tk.read_torcs(tmp_path / "t.xml")
    # The track's own surfaces remain; surfaces.xml's are absent.
    assert b.surfaces["rroad"] == (1.1, 0.01) and "asphalt-lines" not in b.surfaces
    assert b.length == pytest.approx(3919.31, rel=5e-4)


def test_errors_name_the_file_and_problem(tmp_path):
    with pytest.raises(tk.TrackError, match="nor a file"):
        tk.load("no-such-track")
    bad = tmp_path / "trunc.xml"
    bad.write_text(need(TORCS / "brondehach.xml").read_text()[:5000])
    with pytest.raises(tk.TrackError, match="trunc.xml.*malformed"):
        tk.load(bad)
    csv = tmp_path / "few.csv"
    csv.write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n0,0,5,5\n10,0,5,5\n10,10,5,5\n")
    with pytest.raises(tk.TrackError, match="few.csv.*3 points"):
        tk.load(csv)
    rows = [
        f"{100 * math.cos(a)},{100 * math.sin(a)},5,5" for a in np.arange(0, 6.28, 0.1)
    ]
    nan = tmp_path / "nan.csv"
    nan.write_text("\n".join(rows[:10] + ["nan,1,5,5"] + rows[11:]) + "\n")
    with pytest.raises(tk.TrackError, match="nan.csv.*NaN"):
        tk.load(nan)
    neg = tmp_path / "neg.csv"
    neg.write_text("\n".join(rows[:10] + ["0,100,-1,5"] + rows[11:]) + "\n")
    with pytest.raises(tk.TrackError, match="neg.csv.*non-positive"):
        tk.load(neg)
    with pytest.raises(tk.TrackError, match="unknown track format"):
        tk.load(csv.with_suffix(".txt").write_text("") or csv.with_suffix(".txt"))


def test_track_is_a_pytree():
    trk = tk.circle(50.0)
    leaves, tree = jax.tree_util.tree_flatten(trk)
    assert len(leaves) == len(tk.ARRAY_FIELDS)
    back = jax.tree_util.tree_unflatten(tree, leaves)
    assert back.name == "circle" and back.n == trk.n
    assert all(leaf.dtype == jnp.float32 for leaf in leaves)


PROJ = jax.jit(jax.vmap(tk.project, in_axes=(None, 0, 0, 0)))


def test_project_exact_on_circle_and_straight():
    # A stadium: straights along y = 0 (x in [0, 200]) and y = 2R, half circles R = 40.
    trk = tk.stadium(200.0, 40.0)
    rng = np.random.default_rng(0)
    n = 512
    s_true = rng.uniform(1.0, 199.0, n)  # first straight, clear of the bends
    d_true = rng.uniform(-6.0, 6.0, n)
    s, d, h = PROJ(trk, s_true, d_true, s_true + rng.uniform(-10, 10, n))
    np.testing.assert_allclose(s, s_true, atol=1e-2)
    np.testing.assert_allclose(d, d_true, atol=1e-2)
    np.testing.assert_allclose(h, 0.0, atol=1e-5)
    # On the first half circle: centre (200, 40), angle phi from -pi/2.
    phi = rng.uniform(0.0, math.pi, n)
    rho = 40.0 - rng.uniform(-6.0, 6.0, n)
    x = 200.0 + rho * np.sin(phi)
    y = 40.0 - rho * np.cos(phi)
    s, d, h = PROJ(trk, x, y, 200.0 + 40.0 * phi)
    # The polyline's chords sit inside the arc by at most R (1 - cos(dphi / 2)).
    sag = 40.0 * (1 - math.cos(float(trk.spacing) / 80.0))
    np.testing.assert_allclose(d, 40.0 - rho, atol=sag + 1e-3)
    # Off the centre line a chord maps angle to s slightly non-linearly: by at most
    # |d| / R * spacing / 2.
    ds = float(trk.spacing)
    err = np.abs(np.asarray(s) - (200.0 + 40.0 * phi))
    assert np.all(err <= 1e-2 + np.abs(40.0 - rho) / 40.0 * ds / 2.0)
    assert err[np.abs(40.0 - rho) < 0.5].max() < 1e-2
    np.testing.assert_allclose(np.asarray(tk.wrap_angle(h - phi)), 0.0, atol=2e-2)


def _brute_project(trk, x, y):
    px, py = np.asarray(trk.x, np.float64), np.asarray(trk.y, np.float64)
    ax, ay = px[:, None], py[:, None]
    ex, ey = np.roll(px, -1)[:, None] - ax, np.roll(py, -1)[:, None] - ay
    t = np.clip(((x - ax) * ex + (y - ay) * ey) / (ex**2 + ey**2), 0, 1)
    dist = np.hypot(x - ax - t * ex, y - ay - t * ey)
    k = dist.argmin(0)
    cols = np.arange(x.size)
    s = np.asarray(trk.s, np.float64)[k] + t[k, cols] * float(trk.spacing)
    return s, dist[k, cols]


def test_project_matches_brute_force_on_brondehach_and_wraps():
    trk = tk.load("brondehach")
    L = float(trk.length)
    rng = np.random.default_rng(1)
    n = 4000
    s0 = rng.uniform(0.0, L, n)
    s0[:400] = rng.uniform(-20.0, 20.0, 400) % L  # around the start line
    d0 = rng.uniform(-9.0, 9.0, n)
    h = np.asarray(tk.interp(trk, trk.heading, s0 - 0.5 * float(trk.spacing)))
    x = np.asarray(tk.interp(trk, trk.x, s0)) - np.sin(h) * d0
    y = np.asarray(tk.interp(trk, trk.y, s0)) + np.cos(h) * d0
    hint = s0 + rng.uniform(-12.0, 12.0, n)  # hints on both sides of the start line
    hint[:100] -= L  # and any real number
    s, d, _ = PROJ(trk, x, y, hint)
    s_b, dist_b = _brute_project(trk, x, y)
    ds = (np.asarray(s) - s_b + L / 2) % L - L / 2
    assert np.abs(ds).max() < 1e-2
    assert np.abs(np.abs(np.asarray(d)) - dist_b).max() < 1e-2
    assert np.all((np.asarray(s) >= 0) & (np.asarray(s) < L))
    tp = np.asarray(tk.track_pos(trk, s, d))
    np.testing.assert_allclose(tp, np.asarray(d) / 6.5, atol=1e-6)
    # locate() searches everything and agrees.
    s_l, d_l, _ = jax.jit(jax.vmap(tk.locate, in_axes=(None, 0, 0)))(
        trk, x[:500], y[:500]
    )
    np.testing.assert_allclose(np.abs(d_l), dist_b[:500], atol=1e-2)


def test_project_gradients_are_finite():
    trk = tk.load("brondehach")

    def f(x, y):
        s, d, h = tk.project(trk, x, y, 10.0)
        return s + d + h

    g = jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1))))
    # On a vertex, on the centre line, on and beyond a polyline corner.
    xs = jnp.array(
        [trk.x[10], trk.x[10], trk.x[12] + 3.0, trk.x[9] * 0.5 + trk.x[10] * 0.5]
    )
    ys = jnp.array(
        [trk.y[10], trk.y[10] + 2.0, trk.y[12] - 4.0, trk.y[9] * 0.5 + trk.y[10] * 0.5]
    )
    gx, gy = g(xs, ys)
    assert np.all(np.isfinite(gx)) and np.all(np.isfinite(gy))
    # Straight start: ds/dx = 1, dd/dy = 1 on the centre line.
    gs = jax.grad(lambda x: tk.project(trk, x, trk.y[5], 5.0)[0])(trk.x[5] + 0.3)
    assert float(gs) == pytest.approx(1.0, abs=1e-3)


def test_brondehach_pit_wall_is_a_barrier_and_every_drivable_surface_grips():
    # The last ~180 m (pit straight) have a right border of style "wall" (2 m high,
    # surface armco, friction 0): TORCS collides with it, so the barrier face is the
    # road edge there, and every surface a wheel can reach has friction > 0.
    t = tk.to_numpy(tk.load("brondehach"))
    at_wall = t["barrier_right"] <= t["width_right"] + 1e-6
    assert 150 < at_wall.sum() < 250
    assert np.all(t["s"][at_wall] > 3600.0)
    for side in ("left", "right"):
        assert np.all(t[f"friction_border_{side}"][t[f"border_{side}"] > 0] > 0.5)
        assert np.all(t[f"friction_side_{side}"][t[f"side_{side}"] > 0] > 0.5)
        assert np.all(t["friction_road"] > 1.0)
