"""Track loaders, the shipped table and the Frenet projection."""

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import track as tk
from a4wd_jax import track_torcs as tt
from a4wd_jax import track_tumftm as tu
from tests.conftest import shared_file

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
    b = tt.read_torcs(need(TORCS / "brondehach.xml"))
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
    b = tt.read_torcs(need(TORCS / "g-track-1.xml"))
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
    poly = tu.polyline_length(path)
    assert poly == pytest.approx(3904.5, abs=0.5)
    assert float(trk.length) == pytest.approx(poly, rel=5e-3)
    assert abs(abs(heading_turn(trk)) - 2 * math.pi) < 1e-3
    total = np.asarray(trk.width_left + trk.width_right)
    assert 7.4 < total.min() and total.max() < 12.1


def test_entity_dropped_without_surfaces_xml(tmp_path):
    src = need(TORCS / "brondehach.xml")
    (tmp_path / "t.xml").write_text(src.read_text())
    b = tt.read_torcs(tmp_path / "t.xml")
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


# --- Figure-eights: a net turn of 0 and a centre line that crosses itself ---------

WHEEL_2 = Path("/usr/share/games/torcs/tracks/road/wheel-2/wheel-2.xml")


def need_wheel_2() -> Path:
    if not WHEEL_2.exists():
        pytest.skip(
            f"TORCS's wheel-2 not installed ({WHEEL_2}; `apt-get install torcs-data`)"
        )
    return WHEEL_2


def torcs_xml(segments, width: float = 12.0, main: str = "") -> str:
    """A minimal TORCS version-4 track XML with the given segments.

    Each segment is ``("str", lg)`` or ``("lft" | "rgt", arc_deg, radius)``; ``main``
    is extra XML inside `Main Track`.
    """
    body = []
    for k, (kind, *vals) in enumerate(segments):
        if kind == "str":
            attrs = f'<attnum name="lg" unit="m" val="{vals[0]}"/>'
        else:
            attrs = (
                f'<attnum name="arc" unit="deg" val="{vals[0]}"/>'
                f'<attnum name="radius" unit="m" val="{vals[1]}"/>'
            )
        body.append(
            f'<section name="s{k}"><attstr name="type" val="{kind}"/>{attrs}</section>'
        )
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n<params name="test" type="param">'
        '<section name="Header"><attstr name="name" val="synthetic"/>'
        '<attnum name="version" val="4"/></section><section name="Main Track">'
        f'<attnum name="width" unit="m" val="{width}"/>'
        '<attnum name="profil steps length" unit="m" val="4.0"/>'
        f'{main}<section name="Track Segments">{"".join(body)}</section>'
        "</section></params>\n"
    )


# A straight along +x, a 270 deg left turn, a straight down through the first one at
# x = 75 (R < 225 < 2 R makes it cross), a 270 deg right turn and back to the start.
R8 = 150.0
FIGURE_EIGHT = [
    ("str", 225.0),
    ("lft", 270.0, R8),
    ("str", 2 * R8),
    ("rgt", 270.0, R8),
    ("str", 75.0),
]
LENGTH_8 = 600.0 + 3.0 * math.pi * R8
CROSS_8 = (75.0, 225.0 + 1.5 * math.pi * R8 + R8)  # [m] s of the two passes


def test_figure_eight_xml_loads_and_its_crossing_is_found(tmp_path):
    path = tmp_path / "eight.xml"
    path.write_text(torcs_xml(FIGURE_EIGHT))
    b = tt.read_torcs(path)
    assert b.length == pytest.approx(LENGTH_8, rel=1e-9)
    assert b.total_turn == pytest.approx(0.0, abs=1e-9)
    assert b.closure_distance < 1e-6
    assert tt.check_closed(b, str(path)) == 0
    trk = tk.load(path)
    assert heading_turn(trk) == pytest.approx(0.0, abs=1e-4)
    assert trk.n == round(LENGTH_8)
    np.testing.assert_allclose(tk.crossings(trk), [CROSS_8], atol=1e-2)
    # The same loop from Pieces samples to the same centre line.
    arc = 1.5 * math.pi * R8
    pieces = [tk.Piece(225.0), tk.Piece(arc, 1 / R8), tk.Piece(2 * R8)]
    pieces += [tk.Piece(arc, -1 / R8), tk.Piece(75.0)]
    ref = tk.from_pieces(pieces)
    np.testing.assert_allclose(np.asarray(trk.x), np.asarray(ref.x), atol=1e-3)
    np.testing.assert_allclose(np.asarray(trk.y), np.asarray(ref.y), atol=1e-3)
    # Ordinary circuits have no crossing and wind once.
    assert tk.crossings(tk.stadium(200.0, 40.0)).shape == (0, 2)
    two = tmp_path / "twice.xml"
    two.write_text(torcs_xml([("lft", 720.0, 50.0)]))
    assert tt.check_closed(tt.read_torcs(two), "twice") == 2


@pytest.mark.parametrize(
    "segments, why",
    [
        (FIGURE_EIGHT[:-1] + [("str", 60.0)], "gap 15.00 m"),  # ends 15 m short
        (FIGURE_EIGHT[:3] + [("rgt", 260.0, R8), ("str", 75.0)], "net turn 10.00"),
        ([("lft", 350.0, 50.0)], "net turn 350.00"),
    ],
)
def test_a_loop_that_does_not_close_is_refused(tmp_path, segments, why):
    path = tmp_path / "open.xml"
    path.write_text(torcs_xml(segments))
    with pytest.raises(tk.TrackError, match=f"open.xml: the loop does not cl.*{why}"):
        tt.load_torcs(path)


def test_wheel_2_the_torcs_figure_eight():
    path = need_wheel_2()
    b = tt.read_torcs(path)
    # TORCS's trackgen (1.3.7) -z: length 6205.462891 m, end off by (-0.242, -0.095) m.
    assert b.length == pytest.approx(6205.462891, rel=1e-6)
    assert b.n_segments == 59 and len(b.pieces) == 1200
    assert b.closure_distance == pytest.approx(0.26, abs=0.01)
    assert abs(b.total_turn) < 1e-6 and tt.check_closed(b, str(path)) == 0
    trk = tk.load(path)
    assert trk.n == 6205 and abs(heading_turn(trk)) < 1e-4
    np.testing.assert_allclose(tk.crossings(trk), [[2383.1, 4947.6]], atol=0.5)


def _project_at_crossing(trk, s_a, s_b, offsets):
    """Project points around the crossing with hints on either pass."""
    xc = float(tk.interp(trk, trk.x, s_a))
    yc = float(tk.interp(trk, trk.y, s_a))
    x, y = xc + offsets[:, 0], yc + offsets[:, 1]
    m = len(x)
    s_on_a, d_a, _ = PROJ(trk, x, y, np.full(m, s_a) + np.linspace(-4, 4, m))
    s_on_b, d_b, _ = PROJ(trk, x, y, np.full(m, s_b) + np.linspace(4, -4, m))
    return np.asarray(s_on_a), np.asarray(d_a), np.asarray(s_on_b), np.asarray(d_b)


def test_project_keeps_to_the_pass_of_its_hint_at_a_crossing(tmp_path):
    path = tmp_path / "eight.xml"
    path.write_text(torcs_xml(FIGURE_EIGHT))
    trk = tk.load(path)
    s_a, s_b = CROSS_8
    rng = np.random.default_rng(5)
    off = rng.uniform(-5.0, 5.0, (64, 2))  # inside both roads (half width 6 m)
    sa, da, sb, db = _project_at_crossing(trk, s_a, s_b, off)
    # Pass A runs along +x, pass B along -y (its left is +x).
    np.testing.assert_allclose(sa, s_a + off[:, 0], atol=1e-2)
    np.testing.assert_allclose(da, off[:, 1], atol=1e-2)
    np.testing.assert_allclose(sb, s_b - off[:, 1], atol=1e-2)
    np.testing.assert_allclose(db, off[:, 0], atol=1e-2)


def test_project_keeps_to_the_pass_of_its_hint_on_wheel_2():
    trk = tk.load(need_wheel_2())
    ((s_a, s_b),) = tk.crossings(trk)
    off = np.random.default_rng(6).uniform(-4.0, 4.0, (64, 2))
    sa, da, sb, db = _project_at_crossing(trk, s_a, s_b, off)
    assert np.abs(sa - s_a).max() < 10.0 and np.abs(sb - s_b).max() < 10.0
    assert np.abs(da).max() < 6.0 and np.abs(db).max() < 6.0


# --- Malformed inputs: one TrackError each, naming the file and the problem --------


def _first_after(text: str, anchor: str, old: str, new: str) -> str:
    i = text.index(anchor)
    j = text.index(old, i)
    return text[:j] + new + text[j + len(old) :]


SEGS = '<section name="Track Segments">'
RADIUS = '<attnum name="radius" unit="m" val="306.0" />'
XML_CORRUPTIONS = {
    "truncated": (lambda t: t[: len(t) // 2], "malformed or truncated XML"),
    "invalid": (lambda t: t.replace("</section>", "</sectoin>", 1), "malformed"),
    "zero radius": (
        lambda t: t.replace(RADIUS, RADIUS.replace("306.0", "0.0")),
        "segment .* needs positive radius .*radius 0 m",
    ),
    "negative radius": (
        lambda t: t.replace(RADIUS, RADIUS.replace("306.0", "-306.0")),
        "positive radius .*radius -306 m",
    ),
    "unknown type": (
        lambda t: _first_after(t, SEGS, 'val="rgt"', 'val="zig"'),
        "unknown type 'zig'",
    ),
    "negative road width": (
        lambda t: _first_after(t, '<section name="Main Track">', "13.0", "-13.0"),
        "non-positive road width -13 m",
    ),
    "negative side width": (
        lambda t: _first_after(t, SEGS, 'val="4.0"', 'val="-4.0"'),
        "segment 'end line': negative left side or border width",
    ),
    "negative border width": (
        lambda t: _first_after(t, SEGS, 'val="1.0"', 'val="-1.0"'),
        "negative left side or border width .*border -1 m",
    ),
    "not a number": (
        lambda t: t.replace(RADIUS, RADIUS.replace("306.0", "abc")),
        "radius = 'abc' is no number",
    ),
    "not finite": (
        lambda t: t.replace(RADIUS, RADIUS.replace("306.0", "inf")),
        "radius = 'inf' is not finite",
    ),
    "unknown unit": (
        lambda t: t.replace(RADIUS, RADIUS.replace('"m"', '"furlong"')),
        "unknown unit 'furlong'",
    ),
    "empty": (lambda t: "", "empty file"),
    "blank": (lambda t: "\n  \n", "empty file"),
}


def _assert_one_line(err, path):
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg, msg


@pytest.mark.parametrize("case", sorted(XML_CORRUPTIONS))
def test_malformed_torcs_xml(tmp_path, case):
    corrupt, why = XML_CORRUPTIONS[case]
    text = shared_file("torcs", "brondehach.xml").read_text()
    path = tmp_path / "bad.xml"
    path.write_text(corrupt(text))
    assert path.read_text() != text
    with pytest.raises(tk.TrackError, match=f"bad.xml: .*{why}") as err:
        tk.load(path)
    _assert_one_line(err, path)


@pytest.mark.parametrize(
    "xml, why",
    [
        (torcs_xml([]), "no segments in 'Main Track/Track Segments'"),
        (torcs_xml([("str", 100.0)]).replace('"Main Track"', '"Main"'), "no 'Main"),
        (
            torcs_xml([("str", 100.0)]).replace('name="type"', 'name="kind"'),
            "no segments with a 'type'",
        ),
        (torcs_xml([("str", -5.0)]), "segment 's0': non-positive length -5 m"),
    ],
    ids=["no segments", "no main track", "no types", "negative length"],
)
def test_torcs_xml_without_usable_segments(tmp_path, xml, why):
    path = tmp_path / "bare.xml"
    path.write_text(xml)
    with pytest.raises(tk.TrackError, match=f"bare.xml: {why}") as err:
        tt.read_torcs(path)
    _assert_one_line(err, path)


def _csv_rows(lines, k):
    return lines[:1] + lines[1 : k + 1]


CSV_CORRUPTIONS = {
    "NaN": (lambda ls: ls[:5] + ["nan,1.0,5.0,5.0"] + ls[6:], "NaN or missing"),
    "text": (lambda ls: ls[:5] + ["a,b,c,d"] + ls[6:], "NaN or missing"),
    "3 points": (lambda ls: _csv_rows(ls, 3), "3 points, need at least 5"),
    "3 columns": (
        lambda ls: [ln.rsplit(",", 1)[0] for ln in ls],
        "3 columns, want 4",
    ),
    "5 columns": (lambda ls: [ln + ",1.0" for ln in ls], "5 columns, want 4"),
    "ragged": (
        lambda ls: ls[:5] + [ls[5].rsplit(",", 1)[0]] + ls[6:],
        "cannot read as a TUMFTM CSV .*got 3 columns instead of 4",
    ),
    "comments only": (lambda ls: ls[:1], "no data rows"),
    "empty": (lambda ls: [], "empty file"),
}


@pytest.mark.parametrize("case", sorted(CSV_CORRUPTIONS))
def test_malformed_tumftm_csv(tmp_path, case):
    corrupt, why = CSV_CORRUPTIONS[case]
    lines = shared_file("tumftm", "BrandsHatch.csv").read_text().splitlines()
    path = tmp_path / "bad.csv"
    rows = corrupt(lines)
    path.write_text("\n".join(rows) + "\n" if rows else "")
    with pytest.raises(tk.TrackError, match=f"bad.csv: {why}") as err:
        tk.load(path)
    _assert_one_line(err, path)


@pytest.mark.parametrize(
    "loader, name, why",
    [
        (tt.read_torcs, "gone.xml", "gone.xml: no such file"),
        (tt.load_torcs, "gone.xml", "gone.xml: no such file"),
        (tu.load_tumftm, "gone.csv", "gone.csv: no such file"),
        (tk.load, "gone.csv", "gone.csv: neither a shipped track .* nor a file"),
    ],
)
def test_missing_file(tmp_path, loader, name, why):
    with pytest.raises(tk.TrackError, match=why) as err:
        loader(tmp_path / name)
    _assert_one_line(err, tmp_path / name)


def test_read_torcs_steps_are_callable_alone(tmp_path):
    # The loader's named steps, on the figure-eight's first turn.
    path = tmp_path / "eight.xml"
    path.write_text(torcs_xml(FIGURE_EIGHT))
    top = tt.parse_torcs_xml(path)
    main, segs = tt.torcs_sections(top, "eight")
    assert list(segs.children) == ["s0", "s1", "s2", "s3", "s4"]
    turn = segs.children["s1"]
    length, r0, r1, arc = tt.torcs_segment_shape(turn, "lft", "s1", "eight")
    assert (r0, r1) == (R8, R8) and arc == pytest.approx(1.5 * math.pi)
    steps = tt.torcs_segment_steps(turn, length, 4.0, "s1", "eight")
    assert steps == int(length / 4.0) + 1
    sub_len, arcs = tt.torcs_sub_segments("lft", length, r0, r1, arc, steps)
    assert sub_len * steps == pytest.approx(length) and sum(arcs) == pytest.approx(arc)
    side = tt.torcs_side_defaults(main, "Left", "eight")
    assert side == tt.TorcsSide()
    nxt, w0, w1 = tt.torcs_segment_side(side, turn, "Left", "s1", "eight")
    assert nxt == side and (w0, w1) == (0.0, 0.0)
    sides = {sd: (side, 0.0, 0.0) for sd in ("Left", "Right")}
    pieces = tt.torcs_segment_pieces(sub_len, arcs, 6.0, sides, (1.1, 0.01), {})
    assert len(pieces) == steps and pieces[0].curvature == pytest.approx(1 / R8)
