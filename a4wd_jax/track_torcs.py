"""TORCS version-4 track XML (`tracks/road/*/*.xml`) as a `Track`.

The centre line is built the way TORCS's `src/libs/track/track4.cpp` (`CreateSegRing`,
`addSides`) builds it: every segment is cut into ``steps`` sub-segments,
``steps = int(length / step) + 1`` with ``step`` the `profil steps length` and
``length = arc * (r_start + r_end) / 2`` (or the segment's own `profil steps`). In a
turn whose radius changes, all sub-segments have the same length and their radii step
linearly, ``r_k = r_start + k (r_end - r_start) / (steps - 1)``; the common length is
scaled so that the sub-arcs ``length_k / r_k`` add up to the turn's arc. (The sum of
arc x mean radius overestimates brondehach by 80 m; this rule gives TORCS's 3919.31 m.)

Side widths vary linearly along a segment, border widths and surfaces are per
segment, and every unset value is inherited from the previous segment, then from
`Main Track`, as in TORCS. A `fence` barrier has no width, a `wall` has its own. A
border of style `wall` (brondehach's pit wall) is a wall at the road's edge: its border
and the side beyond it get zero width, so the barrier face is the road edge. Elevation,
banking and the pit lane are ignored: the model is planar.

A loop must close: its end within 5 m of its start and its net turn a multiple of
360 deg (`check_closed`): +-360 deg for a circuit, 0 for a figure-eight such as TORCS's
wheel-2, whose crossing is a bridge that the planar model flattens; `track.project` and
`lidar.scan` look only near the car in arc length, so the other pass at the crossing is
neither projected on nor seen.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from a4wd_jax.track import (
    Piece,
    Track,
    TrackError,
    check_file,
    from_pieces,
    integrate_pieces,
)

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


def parse_torcs_xml(path: str | Path) -> _Section:
    """The GfParm tree of a TORCS XML file (entities resolved, see `_read_xml_text`).

    Raises:
        TrackError: a missing, empty, truncated or otherwise malformed file.
    """
    path = Path(path)
    check_file(path)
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
    _, (xe, ye, he) = integrate_pieces(pieces)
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
