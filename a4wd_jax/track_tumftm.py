"""TUMFTM race-track database CSV (x, y, right and left width) as a `Track`.

A periodic cubic spline through the points gives heading and curvature; the CSV has no
border, side or barrier, so a 5 m grass side and a barrier beyond it are assumed
(`load_tumftm`).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from a4wd_jax.track import Track, TrackError, check_file, from_arrays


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
    check_file(path)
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
    return from_arrays(arrays, path.stem, src)


def polyline_length(path: str | Path) -> float:
    """[m] length of the closed polyline through a TUMFTM CSV's points."""
    raw = np.atleast_2d(np.genfromtxt(path, delimiter=",", comments="#"))
    pts = raw[:, :2]
    return float(np.sum(np.hypot(*(np.roll(pts, -1, axis=0) - pts).T)))
