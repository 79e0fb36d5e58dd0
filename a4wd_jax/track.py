"""Track geometry: loaders, the `Track` pytree and the Frenet projection.

A track is a closed centre line sampled at a uniform arc-length spacing of about 1 m,
with the road half widths and, per side, the border (curb or grass edge), the side
(grass, sand) and the barrier beside it. Sources:

- TORCS version-4 track XML (`tracks/road/*/*.xml`). The centre line is built the way
  TORCS's `src/libs/track/track4.cpp` (`CreateSegRing`, `addSides`) builds it: every
  segment is cut into ``steps`` sub-segments, ``steps = int(length / step) + 1`` with
  ``step`` the `profil steps length` and ``length = arc * (r_start + r_end) / 2`` (or
  the segment's own `profil steps`). In a turn whose radius changes, all sub-segments
  have the same length and their radii step linearly,
  ``r_k = r_start + k (r_end - r_start) / (steps - 1)``; the common length is scaled
  so that the sub-arcs ``length_k / r_k`` add up to the turn's arc. (The sum of arc x
  mean radius overestimates brondehach by 80 m; this rule gives TORCS's 3919.31 m.)
  Side widths vary linearly along a segment, border widths and surfaces are per
  segment, and every unset value is inherited from the previous segment, then from
  `Main Track`, as in TORCS. A `fence` barrier has no width, a `wall` has its own. A
  border of style `wall` (brondehach's pit wall) is a wall at the road's edge: its
  border and the side beyond it get zero width, so the barrier face is the road edge.
  Elevation, banking and the pit lane are ignored: the model is planar.
  A loop must close: its end within 5 m of its start and its net turn a multiple
  of 360 deg (`check_closed`): +-360 deg for a circuit, 0 for a figure-eight such as
  TORCS's wheel-2, whose crossing is a bridge that the planar model flattens; `project`
  and `lidar.scan` look only near the car in arc length, so the other pass at the
  crossing is neither projected on nor seen.
- TUMFTM race-track database CSV (``x_m, y_m, w_tr_right_m, w_tr_left_m``): a periodic
  cubic spline through the points gives heading and curvature; the CSV has no border,
  side or barrier, so a 5 m grass side and a barrier beyond it are assumed.
- ``"brondehach"``: shipped inside the package as a table that this loader generated
  from TORCS's file (``experiments/make_track_table.py`` regenerates it).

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
import re
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

DATA_DIR = Path(__file__).resolve().parent / "data"
SHIPPED = ("brondehach",)

# [-] defaults that TORCS's getTrackSurface gives a surface without the attribute
_TORCS_DEFAULT_FRICTION = 0.8
_TORCS_DEFAULT_ROLLING = 0.001

# GfParm unit names -> factor to SI (m, rad, fraction).
_UNITS = {
    None: 1.0,
    "": 1.0,
    "m": 1.0,
    "M": 1.0,
    "km": 1000.0,
    "cm": 0.01,
    "mm": 0.001,
    "ft": 0.3048,
    "feet": 0.3048,
    "in": 0.0254,
    "inch": 0.0254,
    "deg": math.pi / 180.0,
    "rad": 1.0,
    "%": 0.01,
}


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


def _track_from_numpy(arrays: dict, name: str, source: str) -> Track:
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


def _integrate_pieces(pieces: list[Piece]):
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
    return _track_from_numpy(sample_pieces(pieces, spacing), name, source or name)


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
    starts, _ = _integrate_pieces(pieces)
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


class _Section:
    """A GfParm section: attributes (name -> (kind, value, unit)) and subsections."""

    def __init__(self, name: str):
        self.name = name
        self.attrs: dict[str, tuple[str, str, str | None]] = {}
        self.children: dict[str, _Section] = {}

    def merge(self, elem: ET.Element, source: str) -> None:
        for child in elem:
            tag = child.tag
            cname = child.get("name")
            if tag == "section":
                if cname is None:
                    raise TrackError(f"{source}: a <section> without a name")
                sub = self.children.get(cname)
                if sub is None:
                    sub = self.children[cname] = _Section(cname)
                sub.merge(child, source)
            elif tag in ("attnum", "attstr"):
                if cname is None or child.get("val") is None:
                    raise TrackError(f"{source}: an <{tag}> without name or val")
                self.attrs[cname] = (tag, child.get("val"), child.get("unit"))

    def sub(self, *names: str) -> _Section | None:
        sec = self
        for nm in names:
            sec = sec.children.get(nm) if sec is not None else None
        return sec

    def num(self, key: str, default, source: str):
        if key not in self.attrs:
            return default
        _, val, unit = self.attrs[key]
        if unit not in _UNITS:
            raise TrackError(f"{source}: unknown unit {unit!r} of {self.name}/{key}")
        try:
            value = float(val) * _UNITS[unit]
        except ValueError as err:
            raise TrackError(
                f"{source}: {self.name}/{key} = {val!r} is no number"
            ) from err
        if not math.isfinite(value):
            raise TrackError(f"{source}: {self.name}/{key} = {val!r} is not finite")
        return value

    def str(self, key: str, default):
        return self.attrs[key][1] if key in self.attrs else default


_ENTITY = re.compile(r"&([A-Za-z_][\w.\-]*);")
_DOCTYPE = re.compile(r"<!DOCTYPE\s[^\[>]*(\[.*?\])?\s*>", re.DOTALL)
_ENTITY_DECL = re.compile(r'<!ENTITY\s+([\w.\-]+)\s+SYSTEM\s+"([^"]+)"\s*>')
_XML_DECL = re.compile(r"<\?xml[^>]*\?>")


def _read_xml_text(path: Path) -> str:
    """The track's XML with its DOCTYPE removed and external entities resolved.

    ``&default-surfaces;`` is replaced by the ``surfaces.xml`` beside the track (or the
    file its SYSTEM declaration points to, relative to the track) when there is one,
    and dropped otherwise; every other external entity is dropped.
    """
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise TrackError(f"{path}: cannot read ({err.strerror})") from err
    decls = {}
    m = _DOCTYPE.search(text)
    if m:
        decls = dict(_ENTITY_DECL.findall(m.group(1) or ""))
        text = text[: m.start()] + text[m.end() :]
    text = _XML_DECL.sub("", text)

    def include(name: str) -> str:
        candidates = []
        if name == "default-surfaces":
            candidates.append(path.parent / "surfaces.xml")
        if name in decls:
            candidates.append(path.parent / decls[name])
        for cand in candidates:
            if cand.is_file():
                inc = cand.read_text(encoding="utf-8", errors="replace")
                inc = _DOCTYPE.sub("", _XML_DECL.sub("", inc))
                return _ENTITY.sub(_keep_predefined, inc)
        return ""

    def repl(m: re.Match) -> str:
        name = m.group(1)
        if name in ("amp", "lt", "gt", "quot", "apos"):
            return m.group(0)
        return include(name)

    return _ENTITY.sub(repl, text)


def _keep_predefined(m: re.Match) -> str:
    return m.group(0) if m.group(1) in ("amp", "lt", "gt", "quot", "apos") else ""


@dataclass(frozen=True)
class TorcsBuild:
    """What the TORCS loader computed, in float64, before sampling."""

    pieces: list  # [Piece] the sub-segments, in driving order
    length: float  # [m] sum of the sub-segment lengths (TORCS's track length)
    n_segments: int  # [-] segments in the XML
    closure_distance: float  # [m] distance from the loop's end to its start
    closure_heading: float  # [rad] end heading minus start heading, minus the turns
    total_turn: float  # [rad] sum of the signed sub-arcs (+ CCW)
    name: str  # the header's name
    surfaces: dict  # name -> (friction, rolling resistance)


_SIDES = ("Left", "Right")
_MAX_STEPS = 100_000  # [-] sub-segments of one segment beyond which a file is refused


@dataclass(frozen=True)
class TorcsSide:
    """One side (Left or Right) of the road as a TORCS segment inherits it.

    Every value not set by a segment is carried over from the segment before it, then
    from `Main Track`; `side_width` is the side's width where the previous segment
    ended, which is where the next one starts unless it sets a ``start width``.
    """

    side_surface: str = "grass"
    side_width: float = 0.0  # [m]
    border_surface: str = "grass"
    border_width: float = 0.0  # [m]
    border_style: str = "plan"
    barrier_style: str = "fence"
    barrier_width: float = 0.0  # [m] (a fence has none; read, not used: planar)


def _check_file(path: Path) -> None:
    """Refuse a missing or empty file with a `TrackError` naming it."""
    if not path.is_file():
        raise TrackError(f"{path}: no such file")
    try:
        size = path.stat().st_size
    except OSError as err:
        raise TrackError(f"{path}: cannot read ({err.strerror})") from err
    if size == 0:
        raise TrackError(f"{path}: empty file")


def parse_torcs_xml(path: str | Path) -> _Section:
    """The GfParm tree of a TORCS XML file (entities resolved, see `_read_xml_text`).

    Raises:
        TrackError: a missing, empty, truncated or otherwise malformed file.
    """
    path = Path(path)
    _check_file(path)
    text = _read_xml_text(path)
    if not text.strip():
        raise TrackError(f"{path}: empty file")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        raise TrackError(f"{path}: malformed or truncated XML ({err})") from err
    top = _Section("params")
    top.merge(root, str(path))
    return top


def torcs_sections(top: _Section, src: str) -> tuple[_Section, _Section]:
    """`Main Track` and its `Track Segments`, checking the file's version.

    Raises:
        TrackError: either section missing, no segments, or a version below 3.
    """
    main = top.sub("Main Track")
    if main is None:
        raise TrackError(f"{src}: no 'Main Track' section")
    segs = main.sub("Track Segments")
    if segs is None or not segs.children:
        raise TrackError(f"{src}: no segments in 'Main Track/Track Segments'")
    header = top.sub("Header")
    version = header.num("version", 4, src) if header else 4
    if int(version) < 3:
        raise TrackError(f"{src}: track version {version:g}; only version 4 is read")
    return main, segs


def torcs_surfaces(top: _Section, src: str) -> dict[str, tuple[float, float]]:
    """Surface name -> (friction, rolling resistance) of the `Surfaces` section."""
    surfaces: dict[str, tuple[float, float]] = {}
    sec = top.sub("Surfaces")
    if sec is not None:
        for nm, sub in sec.children.items():
            surfaces[nm] = (
                sub.num("friction", _TORCS_DEFAULT_FRICTION, src),
                sub.num("rolling resistance", _TORCS_DEFAULT_ROLLING, src),
            )
    return surfaces


def _surface(surfaces: dict, name: str) -> tuple[float, float]:
    return surfaces.get(name, (_TORCS_DEFAULT_FRICTION, _TORCS_DEFAULT_ROLLING))


def torcs_side_defaults(main: _Section, sd: str, src: str) -> TorcsSide:
    """The side ``sd`` ("Left" or "Right") as `Main Track` sets it."""
    side = main.sub(f"{sd} Side") or _Section("")
    border = main.sub(f"{sd} Border") or _Section("")
    barrier = main.sub(f"{sd} Barrier") or _Section("")
    style = barrier.str("style", "fence")
    return TorcsSide(
        side_surface=side.str("surface", "grass"),
        side_width=side.num("width", 0.0, src),
        border_surface=border.str("surface", "grass"),
        border_width=border.num("width", 0.0, src),
        border_style=border.str("style", "plan"),
        barrier_style=style,
        barrier_width=0.0 if style == "fence" else barrier.num("width", 0.5, src),
    )


def torcs_segment_side(
    prev: TorcsSide, seg: _Section, sd: str, where: str, src: str
) -> tuple[TorcsSide, float, float]:
    """The side ``sd`` of one segment (TORCS's addSides, read on its first step).

    Returns:
        (side, start, end): the state the next segment inherits, and the side's width
        at this segment's start and end [m].

    Raises:
        TrackError: a negative side or border width.
    """
    sec = seg.sub(f"{sd} Side") or _Section("")
    start = sec.num("start width", prev.side_width, src)
    end = sec.num("end width", sec.num("width", start, src), src)
    side_surface = sec.str("surface", prev.side_surface)
    sec = seg.sub(f"{sd} Border") or _Section("")
    border_width = sec.num("width", prev.border_width, src)
    border_surface = sec.str("surface", prev.border_surface)
    border_style = sec.str("style", prev.border_style)
    sec = seg.sub(f"{sd} Barrier") or _Section("")
    barrier_style = sec.str("style", prev.barrier_style)
    barrier_width = (
        0.0 if barrier_style == "fence" else sec.num("width", prev.barrier_width, src)
    )
    if min(start, end, border_width) < 0.0:
        raise TrackError(
            f"{where}: negative {sd.lower()} side or border width "
            f"(side {start:g} to {end:g} m, border {border_width:g} m)"
        )
    side = TorcsSide(
        side_surface=side_surface,
        side_width=end,
        border_surface=border_surface,
        border_width=border_width,
        border_style=border_style,
        barrier_style=barrier_style,
        barrier_width=barrier_width,
    )
    return side, start, end


def torcs_segment_shape(
    seg: _Section, kind: str, where: str, src: str
) -> tuple[float, float, float, float]:
    """(length [m], radius [m], end radius [m], arc [rad]) of one segment.

    A straight has radius, end radius and arc 0; a turn's length is its arc times
    its mean radius (what TORCS's ``length`` is before the sub-steps).

    Raises:
        TrackError: an unknown type, a turn without positive radii and arc, or a
            non-positive length.
    """
    if kind == "str":
        length = seg.num("lg", 0.0, src)
        radius = radius_end = arc = 0.0
    elif kind in ("lft", "rgt"):
        radius = seg.num("radius", 0.0, src)
        radius_end = seg.num("end radius", radius, src)
        arc = seg.num("arc", 0.0, src)
        if not (radius > 0.0 and radius_end > 0.0 and arc > 0.0):
            raise TrackError(
                f"{where}: a turn needs positive radius and arc (radius {radius:g} m, "
                f"end radius {radius_end:g} m, arc {math.degrees(arc):g} deg)"
            )
        length = (radius + radius_end) / 2.0 * arc
    else:
        raise TrackError(f"{where}: unknown type {kind!r} (want str, lft or rgt)")
    if not length > 0.0:
        raise TrackError(f"{where}: non-positive length {length:g} m")
    return length, radius, radius_end, arc


def torcs_segment_steps(
    seg: _Section, length: float, global_step: float, where: str, src: str
) -> int:
    """How many sub-segments TORCS cuts a segment into (``profil steps [length]``)."""
    if seg.str("profil", "spline") == "spline":
        steps = int(seg.num("profil steps", 1.0, src))
        if steps == 1:
            step_len = seg.num("profil steps length", global_step, src)
            steps = int(length / step_len) + 1 if step_len else 1
    else:
        steps = 1
    if steps > _MAX_STEPS:
        raise TrackError(f"{where}: {steps} profile steps, more than {_MAX_STEPS}")
    return max(steps, 1)


def torcs_sub_segments(
    kind: str, length: float, radius: float, radius_end: float, arc: float, steps: int
) -> tuple[float, list[float]]:
    """The common sub-segment length [m] and each sub-segment's signed arc [rad].

    In a turn whose radius changes the radii step linearly from ``radius`` to
    ``radius_end`` and the common length is scaled so that the sub-arcs add up to
    ``arc`` (see the module docstring); a straight's sub-arcs are 0.
    """
    cur_len = length / steps
    cur_arc = arc / steps
    dradius = (radius_end - radius) / steps
    if radius_end != radius and steps != 1:
        dradius = (radius_end - radius) / (steps - 1)
        tmp = sum(cur_len / (radius + k * dradius) for k in range(steps))
        cur_len *= arc / tmp
    if kind == "str":
        return cur_len, [0.0] * steps
    sign = 1.0 if kind == "lft" else -1.0
    arcs = []
    r = radius
    for _ in range(steps):
        arcs.append(sign * (cur_len / r if dradius != 0.0 else cur_arc))
        r += dradius
    return cur_len, arcs


def torcs_segment_pieces(
    sub_len: float,
    sub_arcs: list[float],
    half_width: float,
    sides: dict[str, tuple[TorcsSide, float, float]],
    road: tuple[float, float],
    surfaces: dict,
) -> list[Piece]:
    """The `Piece`s of one segment's sub-segments.

    Side widths step linearly from the segment's start to its end width. A border of
    style "wall" (brondehach's pit wall) is a wall at the road's edge, as TORCS
    collides with it: that border and the side beyond it get zero width.
    """
    border, start, end = {}, {}, {}
    for sd in _SIDES:
        side, sw, ew = sides[sd]
        wall = side.border_style == "wall"
        border[sd] = 0.0 if wall else side.border_width
        start[sd], end[sd] = (0.0, 0.0) if wall else (sw, ew)
    steps = len(sub_arcs)
    pieces = []
    for k, sub_arc in enumerate(sub_arcs):
        pieces.append(
            Piece(
                length=sub_len,
                curvature=sub_arc / sub_len if sub_arc != 0.0 else 0.0,
                width=(half_width, half_width),
                border=(border["Left"], border["Right"]),
                side_start=tuple(
                    start[sd] + k * (end[sd] - start[sd]) / steps for sd in _SIDES
                ),
                side_end=tuple(
                    start[sd] + (k + 1) * (end[sd] - start[sd]) / steps for sd in _SIDES
                ),
                road=road,
                border_surface=tuple(
                    _surface(surfaces, sides[sd][0].border_surface) for sd in _SIDES
                ),
                side_surface=tuple(
                    _surface(surfaces, sides[sd][0].side_surface) for sd in _SIDES
                ),
            )
        )
    return pieces


def read_torcs(path: str | Path) -> TorcsBuild:
    """Parse a TORCS version-4 track XML into sub-segments as TORCS builds them.

    The steps, each a function of its own: `parse_torcs_xml`, `torcs_sections`,
    `torcs_surfaces`, `torcs_side_defaults`, then per segment `torcs_segment_shape`,
    `torcs_segment_steps`, `torcs_sub_segments`, `torcs_segment_side` and
    `torcs_segment_pieces`.

    Args:
        path: the track XML.

    Returns:
        A `TorcsBuild`.

    Raises:
        TrackError: missing, empty, unreadable or malformed XML, a missing `Main
            Track` or `Track Segments`, an unknown segment type, non-positive
            lengths or radii, or negative widths.
    """
    path = Path(path)
    src = str(path)
    top = parse_torcs_xml(path)
    main, segs = torcs_sections(top, src)
    surfaces = torcs_surfaces(top, src)
    width = main.num("width", 15.0, src)
    if not width > 0.0:
        raise TrackError(f"{src}: non-positive road width {width:g} m")
    global_step = main.num("profil steps length", 0.0, src)
    road_mat = main.str("surface", "asphalt")
    state = {sd: torcs_side_defaults(main, sd, src) for sd in _SIDES}

    pieces: list[Piece] = []
    total_turn = 0.0
    n_segments = 0
    for seg_name, seg in segs.children.items():
        kind = seg.str("type", None)
        if kind is None:
            continue
        n_segments += 1
        where = f"{src}: segment {seg_name!r}"
        road_mat = seg.str("surface", road_mat)
        length, radius, radius_end, arc = torcs_segment_shape(seg, kind, where, src)
        steps = torcs_segment_steps(seg, length, global_step, where, src)
        sub_len, sub_arcs = torcs_sub_segments(
            kind, length, radius, radius_end, arc, steps
        )
        sides = {}
        for sd in _SIDES:
            sides[sd] = torcs_segment_side(state[sd], seg, sd, where, src)
            state[sd] = sides[sd][0]
        for sub_arc in sub_arcs:
            total_turn += sub_arc
        road = _surface(surfaces, road_mat)
        pieces += torcs_segment_pieces(
            sub_len, sub_arcs, width / 2.0, sides, road, surfaces
        )
    if not pieces:
        raise TrackError(f"{src}: no segments with a 'type'")
    _, (xe, ye, he) = _integrate_pieces(pieces)
    header = top.sub("Header")
    return TorcsBuild(
        pieces=pieces,
        length=float(sum(p.length for p in pieces)),
        n_segments=n_segments,
        closure_distance=math.hypot(xe, ye),
        closure_heading=he - total_turn,
        total_turn=total_turn,
        name=header.str("name", path.stem) if header else path.stem,
        surfaces=surfaces,
    )


CLOSURE_GAP = 5.0  # [m] largest gap between a TORCS loop's end and its start
CLOSURE_TURN = 0.05  # [rad] largest miss of the net turn from a multiple of 360 deg


def check_closed(build: TorcsBuild, source: str) -> int:
    """Refuse a TORCS build whose loop does not close; return its winding number.

    A loop closes when its end lies within `CLOSURE_GAP` of its start and its net
    turn is within `CLOSURE_TURN` of a multiple of 360 deg: +-1 for an ordinary
    circuit, 0 for a figure-eight such as TORCS's wheel-2 (whose crossing is a
    bridge; the model is planar, see `crossings`).

    Returns:
        The net turn in whole turns (+ counter-clockwise).

    Raises:
        TrackError: a gap or a net turn beyond those tolerances.
    """
    winding = round(build.total_turn / (2.0 * math.pi))
    miss = build.total_turn - 2.0 * math.pi * winding
    if build.closure_distance > CLOSURE_GAP or abs(miss) > CLOSURE_TURN:
        raise TrackError(
            f"{source}: the loop does not close (gap {build.closure_distance:.2f} m, "
            f"net turn {math.degrees(build.total_turn):.2f} deg; want a gap under "
            f"{CLOSURE_GAP:g} m and a multiple of 360 deg)"
        )
    return winding


def load_torcs(path: str | Path, spacing: float = 1.0) -> Track:
    """Load a TORCS version-4 track XML as a `Track` (see the module docstring).

    Raises:
        TrackError: a file that is not a closed TORCS road track (`check_closed`).
    """
    build = read_torcs(path)
    check_closed(build, str(path))
    return from_pieces(build.pieces, spacing, name=Path(path).stem, source=str(path))


def _periodic_spline_moments(u: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Second derivatives of the periodic cubic spline through p at knots u.

    Args:
        u: [n + 1] knot parameters, u[n] closing the loop.
        p: [n, k] values at the first n knots.

    Returns:
        [n, k] second derivatives at the knots.
    """
    n = p.shape[0]
    h = np.diff(u)
    hm = np.roll(h, 1)  # h_{i-1}
    a = np.zeros((n, n))
    i = np.arange(n)
    a[i, (i - 1) % n] += hm
    a[i, i] += 2.0 * (hm + h)
    a[i, (i + 1) % n] += h
    slope = (np.roll(p, -1, axis=0) - p) / h[:, None]
    rhs = 6.0 * (slope - np.roll(slope, 1, axis=0))
    return np.linalg.solve(a, rhs)


def _spline_eval(u, p, m, q):
    """Value, first and second derivative of the periodic spline at parameters q."""
    n = p.shape[0]
    q = np.mod(q, u[-1])
    i = np.clip(np.searchsorted(u, q, side="right") - 1, 0, n - 1)
    j = (i + 1) % n
    h = (u[i + 1] - u[i])[:, None]
    t = (q - u[i])[:, None]
    r = h - t
    mi, mj, pi, pj = m[i], m[j], p[i], p[j]
    val = (mi * r**3 + mj * t**3) / (6 * h) + (pi / h - mi * h / 6) * r
    val += (pj / h - mj * h / 6) * t
    d1 = (
        (-mi * r**2 + mj * t**2) / (2 * h)
        - (pi / h - mi * h / 6)
        + (pj / h - mj * h / 6)
    )
    d2 = (mi * r + mj * t) / h
    return val, d1, d2


def read_tumftm_rows(path: str | Path) -> np.ndarray:
    """The rows of a TUMFTM CSV as a float64 array [n, 4], checked for shape and NaN.

    Raises:
        TrackError: a missing or empty file, no data rows, a column count other than
            4 (in any row), or NaN or non-numeric values.
    """
    path = Path(path)
    _check_file(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns on a file of comments only
            raw = np.genfromtxt(
                path, delimiter=",", comments="#", dtype=np.float64, ndmin=2
            )
    except (OSError, ValueError) as err:
        why = " ".join(str(err).split())  # numpy's message spans lines
        raise TrackError(f"{path}: cannot read as a TUMFTM CSV ({why})") from err
    if raw.size == 0:
        raise TrackError(f"{path}: no data rows")
    if raw.shape[1] != 4:
        raise TrackError(
            f"{path}: {raw.shape[1]} columns, want 4 "
            "(x_m, y_m, w_tr_right_m, w_tr_left_m)"
        )
    if not np.all(np.isfinite(raw)):
        raise TrackError(f"{path}: NaN or missing values")
    return raw


def load_tumftm(path: str | Path, spacing: float = 1.0) -> Track:
    """Load a TUMFTM race-track CSV (``x_m, y_m, w_tr_right_m, w_tr_left_m``).

    A periodic cubic spline through the points (parametrised by chord length) gives
    positions, heading and curvature; the half widths are interpolated linearly. The
    CSV has no border, side or barrier: a 5 m grass side (friction 0.6, rolling
    resistance 0.15) and a barrier beyond it are assumed; the road gets TORCS's
    `rroad` figures (1.1, 0.01). The track is translated and rotated so that its
    first point is at the origin with heading 0.

    Raises:
        TrackError: a file that `read_tumftm_rows` refuses, fewer than 5 points,
            non-positive widths or repeated points.
    """
    path = Path(path)
    src = str(path)
    raw = read_tumftm_rows(path)
    pts, wr, wl = raw[:, :2], raw[:, 2], raw[:, 3]
    if np.hypot(*(pts[-1] - pts[0])) < 1e-6:
        pts, wr, wl = pts[:-1], wr[:-1], wl[:-1]
    if pts.shape[0] < 5:
        raise TrackError(f"{src}: {pts.shape[0]} points, need at least 5")
    if np.any(wr <= 0.0) or np.any(wl <= 0.0):
        raise TrackError(f"{src}: non-positive track width")
    chord = np.hypot(*(np.roll(pts, -1, axis=0) - pts).T)
    if np.any(chord < 1e-6):
        raise TrackError(f"{src}: repeated consecutive points")
    u = np.concatenate([[0.0], np.cumsum(chord)])
    m = _periodic_spline_moments(u, pts)
    # Dense table of arc length against parameter (Simpson on 32 sub-intervals).
    sub = 32
    q = (
        u[:-1, None] + np.linspace(0.0, 1.0, 2 * sub + 1)[None, :] * chord[:, None]
    ).ravel()
    _, d1, _ = _spline_eval(u, pts, m, q)
    speed = np.hypot(d1[:, 0], d1[:, 1]).reshape(len(chord), 2 * sub + 1)
    hq = (chord / (2 * sub))[:, None]
    seg = (speed[:, 0:-1:2] + 4 * speed[:, 1::2] + speed[:, 2::2]) * hq / 3.0
    cum = np.concatenate([[0.0], np.cumsum(seg.ravel())])
    qk = np.concatenate(
        [
            (
                u[:-1, None]
                + np.linspace(0.0, 1.0, sub + 1)[None, :-1] * chord[:, None]
            ).ravel(),
            [u[-1]],
        ]
    )
    total = float(cum[-1])
    n = max(int(round(total / spacing)), 8)
    s = np.arange(n) * (total / n)
    qs = np.interp(s, cum, qk)
    val, d1, d2 = _spline_eval(u, pts, m, qs)
    heading = np.arctan2(d1[:, 1], d1[:, 0])
    sp = np.hypot(d1[:, 0], d1[:, 1])
    curv = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / sp**3
    ext = np.concatenate([u, [u[-1] + chord[0]]])
    w_l = np.interp(qs, ext[:-1], np.concatenate([wl, wl[:1]]))
    w_r = np.interp(qs, ext[:-1], np.concatenate([wr, wr[:1]]))
    # Start pose at the origin, heading 0.
    c, si = math.cos(-heading[0]), math.sin(-heading[0])
    dx, dy = val[:, 0] - val[0, 0], val[:, 1] - val[0, 1]
    x, y = c * dx - si * dy, si * dx + c * dy
    heading = np.angle(np.exp(1j * (heading - heading[0])))
    side = np.full(n, 5.0)
    arrays = {
        "s": s,
        "x": x,
        "y": y,
        "heading": heading,
        "curvature": curv,
        "width_left": w_l,
        "width_right": w_r,
        "border_left": np.zeros(n),
        "border_right": np.zeros(n),
        "side_left": side,
        "side_right": side,
        "barrier_left": w_l + side,
        "barrier_right": w_r + side,
        "friction_road": np.full(n, 1.1),
        "rolling_road": np.full(n, 0.01),
        "friction_border_left": np.full(n, 1.1),
        "friction_border_right": np.full(n, 1.1),
        "rolling_border_left": np.full(n, 0.01),
        "rolling_border_right": np.full(n, 0.01),
        "friction_side_left": np.full(n, 0.6),
        "friction_side_right": np.full(n, 0.6),
        "rolling_side_left": np.full(n, 0.15),
        "rolling_side_right": np.full(n, 0.15),
        "length": np.float64(total),
    }
    return _track_from_numpy(arrays, path.stem, src)


def polyline_length(path: str | Path) -> float:
    """[m] length of the closed polyline through a TUMFTM CSV's points."""
    raw = np.atleast_2d(np.genfromtxt(path, delimiter=",", comments="#"))
    pts = raw[:, :2]
    return float(np.sum(np.hypot(*(np.roll(pts, -1, axis=0) - pts).T)))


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
    return _track_from_numpy(arrays, name or path.stem, str(path))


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
    if suffix == ".xml":
        return load_torcs(path, spacing)
    if suffix == ".csv":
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
