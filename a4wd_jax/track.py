"""Track geometry: the `Track` pytree, `load`, table I/O and the Frenet projection.

A track is a closed centre line sampled at a uniform arc-length spacing of about 1 m,
with the road half widths and, per side, the border (curb or grass edge), the side
(grass, sand) and the barrier beside it. `load` reads:

- a TORCS version-4 track XML (`a4wd_jax.track_torcs`, built as TORCS's `track4.cpp`
  builds it);
- a TUMFTM race-track database CSV (`a4wd_jax.track_tumftm`, a periodic spline);
- ``"brondehach"``: shipped inside the package as a table that the TORCS loader
  generated from TORCS's file (``experiments/make_track_table.py`` regenerates it);
- a ``*.npz`` table written by `save_table`.

Straights and arcs (`Piece`, `from_pieces`, `circle`, `stadium`) build test tracks.

Conventions: x, y in metres in the track's plane; angles counter-clockwise positive;
heading is the centre line's direction; a left turn has positive curvature; the lateral
offset ``d`` is positive to the left; ``track_pos = d / half_width`` is +1 on the left
road edge and -1 on the right one (TORCS's convention). The first sample is the start
line at (0, 0) with heading 0.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

DATA_DIR = Path(__file__).resolve().parent / "data"
SHIPPED = ("brondehach",)


class TrackError(ValueError):
    """A track file or table that cannot be loaded; the message names file and cause."""


@dataclass(frozen=True)
class Track:
    """A closed centre line sampled uniformly in arc length, with widths and surfaces.

    Every array field has shape ``[N]`` (float32) and holds the value at sample ``i``,
    at arc length ``s[i] = i * length / N``; the sample after ``N - 1`` is sample 0.
    The uniform spacing is an invariant that `project` and `lidar.scan` rely on.
    """

    s: jax.Array  # [m] arc length of each sample from the start line, [N]
    x: jax.Array  # [m] centre-line x, [N]
    y: jax.Array  # [m] centre-line y, [N]
    heading: jax.Array  # [rad] centre-line direction, CCW from +x, in (-pi, pi], [N]
    curvature: jax.Array  # [1/m] centre-line curvature, + for a left turn, [N]
    width_left: jax.Array  # [m] road half width to the left edge (track_pos = +1), [N]
    width_right: jax.Array  # [m] road half width to the right edge (track_pos = -1)
    border_left: jax.Array  # [m] width of the left border (curb/edge) beyond the road
    border_right: jax.Array  # [m] width of the right border beyond the road
    side_left: jax.Array  # [m] width of the left side (grass, sand) beyond the border
    side_right: jax.Array  # [m] width of the right side beyond the border
    barrier_left: jax.Array  # [m] lateral offset of the left barrier face from centre
    barrier_right: jax.Array  # [m] lateral offset of the right barrier face (>0)
    friction_road: jax.Array  # [-] friction coefficient of the road surface
    rolling_road: jax.Array  # [-] rolling resistance coefficient of the road surface
    friction_border_left: jax.Array  # [-] friction of the left border surface
    friction_border_right: jax.Array  # [-] friction of the right border surface
    rolling_border_left: jax.Array  # [-] rolling resistance of the left border
    rolling_border_right: jax.Array  # [-] rolling resistance of the right border
    friction_side_left: jax.Array  # [-] friction of the left side surface
    friction_side_right: jax.Array  # [-] friction of the right side surface
    rolling_side_left: jax.Array  # [-] rolling resistance of the left side
    rolling_side_right: jax.Array  # [-] rolling resistance of the right side
    length: jax.Array  # [m] total centre-line length, scalar
    name: str = field(default="track", metadata=dict(static=True))  # label only

    @property
    def n(self) -> int:
        """Number of samples ``N`` (static)."""
        return int(self.s.shape[-1])

    @property
    def spacing(self) -> jax.Array:
        """[m] arc length between consecutive samples."""
        return self.length / self.n


ARRAY_FIELDS = tuple(f.name for f in dataclasses.fields(Track) if f.name != "name")
jax.tree_util.register_dataclass(
    Track, data_fields=list(ARRAY_FIELDS), meta_fields=["name"]
)


def from_arrays(arrays: dict, name: str, source: str) -> Track:
    """Validate numpy arrays (float64 fine) and build a float32 `Track`."""
    n = np.asarray(arrays["x"]).shape[0]
    out = {}
    for key in ARRAY_FIELDS:
        if key not in arrays:
            raise TrackError(f"{source}: missing field {key!r}")
        a = np.asarray(arrays[key], dtype=np.float64)
        if key == "length":
            if a.shape != ():
                raise TrackError(f"{source}: 'length' must be a scalar")
        elif a.shape != (n,):
            raise TrackError(
                f"{source}: field {key!r} has shape {a.shape}, want ({n},)"
            )
        if not np.all(np.isfinite(a)):
            raise TrackError(f"{source}: field {key!r} holds NaN or infinite values")
        out[key] = a
    if n < 8:
        raise TrackError(f"{source}: {n} samples, need at least 8")
    for key in ("width_left", "width_right"):
        if np.any(out[key] <= 0.0):
            raise TrackError(f"{source}: non-positive road half width in {key!r}")
    if out["length"] <= 0.0:
        raise TrackError(f"{source}: non-positive length")
    ds = out["length"] / n
    if not np.allclose(out["s"], np.arange(n) * ds, atol=1e-3 * ds, rtol=0.0):
        raise TrackError(f"{source}: samples are not uniformly spaced in arc length")
    return Track(
        **{k: jnp.asarray(v, dtype=jnp.float32) for k, v in out.items()}, name=name
    )


def to_numpy(track: Track) -> dict:
    """The track's arrays as a dict of numpy arrays (for saving and plotting)."""
    return {k: np.asarray(getattr(track, k)) for k in ARRAY_FIELDS}


@dataclass(frozen=True)
class Piece:
    """One straight or constant-curvature piece of a centre line, with its sides.

    Widths and surfaces are per side, as ``(left, right)`` tuples; side widths vary
    linearly from ``side_start`` to ``side_end`` along the piece.
    """

    length: float  # [m] arc length of the piece
    curvature: float = 0.0  # [1/m] + left, 0 for a straight
    width: tuple = (6.0, 6.0)  # [m] road half widths (left, right)
    border: tuple = (0.0, 0.0)  # [m] border widths
    side_start: tuple = (5.0, 5.0)  # [m] side widths at the piece's start
    side_end: tuple = (5.0, 5.0)  # [m] side widths at the piece's end
    road: tuple = (1.1, 0.01)  # [-] (friction, rolling resistance) of the road
    border_surface: tuple = ((1.1, 0.01), (1.1, 0.01))  # [-] per side (mu, rr)
    side_surface: tuple = ((0.6, 0.15), (0.6, 0.15))  # [-] per side (mu, rr)


def integrate_pieces(pieces: list[Piece]):
    """Start pose of every piece and the end pose of the last one (float64)."""
    x = y = h = 0.0
    starts = []
    for p in pieces:
        starts.append((x, y, h))
        k, ell = p.curvature, p.length
        if k == 0.0:
            x += ell * math.cos(h)
            y += ell * math.sin(h)
        else:
            h1 = h + k * ell
            x += (math.sin(h1) - math.sin(h)) / k
            y -= (math.cos(h1) - math.cos(h)) / k
            h = h1
    return starts, (x, y, h)


def from_pieces(
    pieces: list[Piece], spacing: float = 1.0, name: str = "track", source: str = ""
) -> Track:
    """Sample a closed centre line made of straights and arcs.

    Args:
        pieces: the pieces in driving order; the loop should close (the closing
            chord from the last sample to the first absorbs any small gap).
        spacing: [m] target sample spacing; the actual one is ``length / N`` with
            ``N = round(length / spacing)``.
        name: label stored in the track.
        source: used in error messages.

    Returns:
        The sampled `Track`.
    """
    return from_arrays(sample_pieces(pieces, spacing), name, source or name)


def sample_pieces(pieces: list[Piece], spacing: float = 1.0) -> dict:
    """Numpy arrays of `from_pieces` (float64), plus nothing else."""
    if not pieces:
        raise TrackError("no track pieces")
    lengths = np.array([p.length for p in pieces], dtype=np.float64)
    if np.any(~np.isfinite(lengths)) or np.any(lengths <= 0.0):
        raise TrackError("a track piece has a non-positive or non-finite length")
    total = float(lengths.sum())
    n = max(int(round(total / spacing)), 8)
    s = np.arange(n) * (total / n)
    s0 = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    idx = np.clip(np.searchsorted(s0, s, side="right") - 1, 0, len(pieces) - 1)
    starts, _ = integrate_pieces(pieces)
    st = np.array(starts)
    u = s - s0[idx]
    k = np.array([p.curvature for p in pieces])[idx]
    x0, y0, h0 = st[idx, 0], st[idx, 1], st[idx, 2]
    h = h0 + k * u
    straight = k == 0.0
    ks = np.where(straight, 1.0, k)
    x = np.where(straight, x0 + u * np.cos(h0), x0 + (np.sin(h) - np.sin(h0)) / ks)
    y = np.where(straight, y0 + u * np.sin(h0), y0 - (np.cos(h) - np.cos(h0)) / ks)
    frac = u / lengths[idx]

    def per(fn):
        return np.array([fn(p) for p in pieces], dtype=np.float64)[idx]

    out = {
        "s": s,
        "x": x,
        "y": y,
        "heading": np.angle(np.exp(1j * h)),
        "curvature": k,
        "length": np.float64(total),
    }
    for j, side in enumerate(("left", "right")):
        out[f"width_{side}"] = per(lambda p, j=j: p.width[j])
        out[f"border_{side}"] = per(lambda p, j=j: p.border[j])
        sw0 = per(lambda p, j=j: p.side_start[j])
        sw1 = per(lambda p, j=j: p.side_end[j])
        out[f"side_{side}"] = sw0 + frac * (sw1 - sw0)
        out[f"barrier_{side}"] = (
            out[f"width_{side}"] + out[f"border_{side}"] + out[f"side_{side}"]
        )
        out[f"friction_border_{side}"] = per(lambda p, j=j: p.border_surface[j][0])
        out[f"rolling_border_{side}"] = per(lambda p, j=j: p.border_surface[j][1])
        out[f"friction_side_{side}"] = per(lambda p, j=j: p.side_surface[j][0])
        out[f"rolling_side_{side}"] = per(lambda p, j=j: p.side_surface[j][1])
    out["friction_road"] = per(lambda p: p.road[0])
    out["rolling_road"] = per(lambda p: p.road[1])
    return out


def circle(radius: float, width: float = 12.0, spacing: float = 1.0) -> Track:
    """A counter-clockwise circle centred on (0, radius), starting at the origin."""
    half = (width / 2.0, width / 2.0)
    return from_pieces(
        [Piece(2.0 * math.pi * radius, 1.0 / radius, half)], spacing, name="circle"
    )


def stadium(
    straight: float, radius: float, width: float = 12.0, spacing: float = 1.0
) -> Track:
    """Two straights joined by two left half circles (counter-clockwise oval)."""
    half = (width / 2.0, width / 2.0)
    arc = math.pi * radius
    pieces = [
        Piece(straight, 0.0, half),
        Piece(arc, 1.0 / radius, half),
        Piece(straight, 0.0, half),
        Piece(arc, 1.0 / radius, half),
    ]
    return from_pieces(pieces, spacing, name="stadium")


def check_file(path: Path) -> None:
    """Refuse a missing or empty file with a `TrackError` naming it."""
    if not path.is_file():
        raise TrackError(f"{path}: no such file")
    try:
        size = path.stat().st_size
    except OSError as err:
        raise TrackError(f"{path}: cannot read ({err.strerror})") from err
    if size == 0:
        raise TrackError(f"{path}: empty file")


def save_table(track: Track, path: str | Path, meta: dict) -> None:
    """Write a track as ``<path>.npz`` (arrays) and ``<path>.json`` (metadata)."""
    path = Path(path)
    arrays = to_numpy(track)
    np.savez_compressed(path.with_suffix(".npz"), **arrays)
    text = json.dumps(meta, indent=2, allow_nan=False)
    path.with_suffix(".json").write_text(text + "\n")


def load_table(path: str | Path, name: str | None = None) -> Track:
    """Read a table written by `save_table`."""
    path = Path(path).with_suffix(".npz")
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise TrackError(f"{path}: cannot read the track table ({err})") from err
    return from_arrays(arrays, name or path.stem, str(path))


def load(name_or_path: str | Path, spacing: float = 1.0) -> Track:
    """Load a track by shipped name, TORCS XML path or TUMFTM CSV path.

    Args:
        name_or_path: ``"brondehach"``, a ``*.xml`` TORCS track, a ``*.csv`` TUMFTM
            track, or a ``*.npz`` table written by `save_table`.
        spacing: [m] sample spacing for the XML and CSV loaders.

    Returns:
        The `Track`.

    Raises:
        TrackError: unknown name, missing file or bad contents (the message says which).
    """
    key = str(name_or_path)
    if key in SHIPPED:
        return load_table(DATA_DIR / f"{key}.npz", name=key)
    path = Path(name_or_path)
    if not path.exists():
        raise TrackError(
            f"{key}: neither a shipped track ({', '.join(SHIPPED)}) nor a file"
        )
    suffix = path.suffix.lower()
    # The format modules build on this module's `Track`; imported on use so that the
    # dependency runs one way (track_torcs -> track), with no import cycle.
    if suffix == ".xml":
        from a4wd_jax.track_torcs import load_torcs

        return load_torcs(path, spacing)
    if suffix == ".csv":
        from a4wd_jax.track_tumftm import load_tumftm  # on use, as above

        return load_tumftm(path, spacing)
    if suffix == ".npz":
        return load_table(path)
    raise TrackError(f"{key}: unknown track format {suffix!r} (want .xml, .csv, .npz)")


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap angles to [-pi, pi)."""
    return jnp.mod(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def _nearest_on_segments(track: Track, x, y, idx):
    """Project (x, y) on the segments idx -> idx + 1 and keep the nearest.

    Args:
        track: the track.
        x, y: [m] scalars.
        idx: [K] int32 segment start indices.

    Returns:
        (s, d, heading): [m], [m] (+ left), [rad], scalars.
    """
    n = track.n
    nxt = (idx + 1) % n
    ax, ay = track.x[idx], track.y[idx]
    ex, ey = track.x[nxt] - ax, track.y[nxt] - ay
    px, py = x - ax, y - ay
    l2 = ex * ex + ey * ey
    t = jnp.clip((px * ex + py * ey) / l2, 0.0, 1.0)
    rx, ry = px - t * ex, py - t * ey
    dist2 = rx * rx + ry * ry
    k = jnp.argmin(dist2)
    i, tk = idx[k], t[k]
    exk, eyk, pxk, pyk = ex[k], ey[k], px[k], py[k]
    cross = (exk * pyk - eyk * pxk) / jnp.sqrt(l2[k])
    # Beyond a segment's end (outside a polyline corner) d is the distance to the
    # vertex; the double where keeps the square root's gradient finite at 0.
    d2 = dist2[k]
    interior = (tk > 0.0) & (tk < 1.0)
    safe = jnp.where(interior | (d2 <= 0.0), 1.0, d2)
    d = jnp.where(interior, cross, jnp.sign(cross) * jnp.sqrt(safe))
    d = jnp.where(~interior & (d2 <= 0.0), 0.0, d)
    s = jnp.mod(track.s[i] + tk * track.spacing, track.length)
    h0 = track.heading[i]
    dh = wrap_angle(track.heading[(i + 1) % n] - h0)
    heading = wrap_angle(h0 + tk * dh)
    return s, d, heading


def project(track: Track, x, y, s_hint, window: int = 16):
    """Frenet coordinates of a point by a local search around ``s_hint``.

    The centre line is taken as the polyline through the samples. The ``2 * window +
    1`` segments around the hint's sample are searched (about ``window`` metres to
    either side), so the cost does not depend on the track's length; the result is
    exact on the polyline when the true foot point lies in that window, i.e. when
    ``s_hint`` is within ``window * spacing`` of the answer (a car moves less than 5 m
    per 0.05 s agent step). Works across the start line (s wraps modulo ``length``).
    Being local in arc length is also what keeps the two passes of a figure-eight's
    crossing apart (see `crossings`): a point on the crossing projects on the pass
    that the hint is on, since the other pass is a whole lobe away in arc.
    For one point; `jax.vmap` it over cars.

    Args:
        track: the track.
        x, y: [m] position (scalars).
        s_hint: [m] a nearby arc length, e.g. the previous step's ``s`` (any real).
        window: [-] static half width of the search in samples.

    Returns:
        (s, d, heading): arc length in [0, length) [m], signed lateral offset, + left
        [m], and the centre-line heading at s [rad] in [-pi, pi).
    """
    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    n = track.n
    i0 = jnp.floor(jnp.mod(s_hint, track.length) / track.spacing).astype(jnp.int32)
    idx = (i0 + jnp.arange(-window, window + 1, dtype=jnp.int32)) % n
    return _nearest_on_segments(track, x, y, idx)


def locate(track: Track, x, y):
    """Like `project` but searching every segment (cost O(N)); for resets and tests.

    At a figure-eight's crossing it returns whichever pass is nearer (either, on the
    crossing itself); follow a car with `project` and its previous ``s`` instead.
    """
    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    return _nearest_on_segments(track, x, y, jnp.arange(track.n, dtype=jnp.int32))


def track_pos(track: Track, s, d):
    """TORCS's track position ``d / half_width``: +1 left edge, -1 right edge.

    Args:
        track: the track.
        s: [m] arc length.
        d: [m] lateral offset, + left.

    Returns:
        [-] track position.
    """
    w_l = interp(track, track.width_left, s)
    w_r = interp(track, track.width_right, s)
    return jnp.where(d >= 0.0, d / w_l, d / w_r)


def interp(track: Track, values: jax.Array, s):
    """Periodic linear interpolation of a per-sample array at arc length s."""
    u = jnp.mod(s, track.length) / track.spacing
    i = jnp.floor(u).astype(jnp.int32)
    f = u - i
    i = i % track.n
    return values[i] * (1.0 - f) + values[(i + 1) % track.n] * f


def edges(track: Track):
    """Road edges (track_pos = +1 and -1) at the samples.

    Returns:
        (xl, yl, xr, yr): [m] arrays [N].
    """
    nx, ny = -jnp.sin(track.heading), jnp.cos(track.heading)
    return (
        track.x + nx * track.width_left,
        track.y + ny * track.width_left,
        track.x - nx * track.width_right,
        track.y - ny * track.width_right,
    )


def crossings(track: Track, chunk: int = 32) -> np.ndarray:
    """Where the centre line crosses itself: the bridge of a figure-eight (numpy).

    The model is planar, so the two passes of a crossing meet in one plane; what keeps
    them apart is that `project` and `lidar.scan` only look at the centre line and
    edges near the car in arc length. An ordinary circuit has no crossing.

    Args:
        track: the track (the centre line is the closed polyline through its samples).
        chunk: [-] segments per box of the broad phase.

    Returns:
        [K, 2] float64 arc lengths [m] of the two passes of each crossing, the
        smaller first, sorted by it; shape (0, 2) when there is none.
    """
    p = np.stack([np.asarray(track.x), np.asarray(track.y)], 1).astype(np.float64)
    n = p.shape[0]
    e = np.roll(p, -1, axis=0) - p
    lo = np.minimum(p, p + e)
    hi = np.maximum(p, p + e)
    n_chunks = -(-n // chunk)
    cl = np.stack([lo[c * chunk : (c + 1) * chunk].min(0) for c in range(n_chunks)])
    ch = np.stack([hi[c * chunk : (c + 1) * chunk].max(0) for c in range(n_chunks)])
    over = np.all((cl[:, None] <= ch[None, :]) & (cl[None, :] <= ch[:, None]), -1)
    found = []
    for ca, cb in np.argwhere(np.triu(over)):
        i = np.arange(ca * chunk, min((ca + 1) * chunk, n))[:, None]
        j = np.arange(cb * chunk, min((cb + 1) * chunk, n))[None, :]
        den = e[i, 0] * e[j, 1] - e[i, 1] * e[j, 0]
        wx, wy = p[j, 0] - p[i, 0], p[j, 1] - p[i, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (wx * e[j, 1] - wy * e[j, 0]) / den
            u = (wx * e[i, 1] - wy * e[i, 0]) / den
        apart = ((j - i) % n > 1) & ((i - j) % n > 1) & (j > i)
        hit = apart & (np.abs(den) > 1e-12) & (t >= 0) & (t < 1) & (u >= 0) & (u < 1)
        for a, b in np.argwhere(hit):
            found.append((i[a, 0] + t[a, b], j[0, b] + u[a, b]))
    ds = float(track.length) / n
    out = np.array(sorted(found), dtype=np.float64).reshape(-1, 2) * ds
    return out
