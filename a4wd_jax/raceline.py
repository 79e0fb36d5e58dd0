"""Minimum-curvature race line inside a track's edges less a margin (numpy, scipy).

The line is one lateral offset ``alpha_i`` [m, + left] along the centre line's normal
at every track sample ``i``, kept inside the road less a margin on each side;
`min_curvature` minimises its ``integral of kappa^2 ds`` (the minimum-curvature problem
of Heilmeier et al. 2019, Vehicle System Dynamics 58(10)) by sequential QP: the
curvature is linearised around the current line, each box-constrained QP is solved by
a primal-dual interior-point method on banded Cholesky solves (`box_qp`), and the step
is line-searched, until no sample moves by more than 1 mm. The result, a `RaceLine`,
resamples itself (`RaceLine.resample`), becomes a `Track` whose centre line is the
race line (`RaceLine.as_track`) and says where it crosses the normal at a centre-line
arc length (`RaceLine.s_at_centre`). A margin that leaves no room: `RaceLineError`.

Details (objective, solver, figures on brondehach): docs/tracks_and_lidar.md,
"Race line".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import CubicSpline
from scipy.linalg import cho_solve_banded, cholesky_banded
from scipy.sparse.linalg import splu

from a4wd_jax import track as trk
from a4wd_jax.cars import CAR7

CAR_WIDTH = CAR7["body_width"]  # [m] car7-trb1's body width, 1.94 m
SAFETY = 0.5  # [m] default clearance between the car's side and the road edge
DEFAULT_MARGIN = 0.5 * CAR_WIDTH + SAFETY  # [m] from the line to each edge: 1.47 m
FINISH_S = 3900.0  # [m] centre-line distance of the standing-start lap (the env's)

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(5)


class RaceLineError(ValueError):
    """A race line that cannot be built; the message names the cause."""


@dataclass(frozen=True)
class RaceLine:
    """A closed race line given at the track's samples (float64 numpy arrays).

    Sample ``i`` lies on the centre line's normal at ``centre_s[i]``; every array has
    shape ``[N]`` (the track's ``N``), the sample after ``N - 1`` is sample 0.
    """

    centre_s: np.ndarray  # [m] centre-line arc length of each sample's normal
    centre_length: float  # [m] the centre line's length (the track's ``length``)
    centre_heading: np.ndarray  # [rad] centre-line heading there (normal = +90 deg)
    alpha: np.ndarray  # [m] lateral offset from the centre line, + left
    x: np.ndarray  # [m] position of the line
    y: np.ndarray  # [m]
    s: np.ndarray  # [m] arc length along the race line, s[0] = 0
    heading: np.ndarray  # [rad] the line's direction, CCW from +x, in (-pi, pi]
    curvature: np.ndarray  # [1/m] the line's curvature, + left
    length: float  # [m] length of the closed race line
    lower: np.ndarray  # [m] bound on alpha: -width_right + margin_right
    upper: np.ndarray  # [m] bound on alpha: width_left - margin_left
    margin: tuple  # [m] (left, right) margins used
    iterations: int  # [-] linearisations (QPs) solved
    converged: bool  # the last step moved no sample by more than ``tol``
    name: str = "raceline"

    @property
    def n(self) -> int:
        """Number of samples ``N``."""
        return int(self.alpha.shape[0])

    def curvature_energy(self) -> float:
        """[1/m] ``integral of kappa^2 ds`` along the line (see `curvature_energy`)."""
        return curvature_energy(self.x, self.y)

    def s_at_centre(self, centre_s: float = FINISH_S) -> float:
        """[m] the line's arc length where it crosses the finish line at ``centre_s``.

        The env measures progress by projecting the car on the centre polyline, so a
        point has centre-line distance ``centre_s`` when it lies on the perpendicular
        to the polyline segment that holds ``centre_s``, through that point. This
        returns where the race line (the polyline through its samples, arc length
        interpolated linearly between them) crosses that perpendicular.

        Args:
            centre_s: [m] centre-line arc length, taken modulo the track length;
                default the standing-start lap's 3900 m.

        Returns:
            [m] arc length along the race line from its sample 0, in [0, length).
        """
        n = self.n
        ds = self.centre_length / n
        u = (float(centre_s) % self.centre_length) / ds
        k = int(math.floor(u)) % n
        f = u - math.floor(u)
        cx, cy = self.centre  # centre polyline (float64)
        k1 = (k + 1) % n
        ex, ey = cx[k1] - cx[k], cy[k1] - cy[k]
        fx, fy = cx[k] + f * ex, cy[k] + f * ey
        s_ext = np.append(self.s, self.length)
        for off in (0, -1, 1, -2, 2, -3, 3):
            j = (k + off) % n
            j1 = (j + 1) % n
            g0 = (self.x[j] - fx) * ex + (self.y[j] - fy) * ey
            g1 = (self.x[j1] - fx) * ex + (self.y[j1] - fy) * ey
            if g0 <= 0.0 <= g1 and g1 > g0:
                t = -g0 / (g1 - g0)
                return float(s_ext[j] + t * (s_ext[j + 1] - s_ext[j])) % self.length
        raise RaceLineError(
            f"the race line does not cross the normal at centre s = {centre_s:g} m "
            "near its sample"
        )

    def lap_distance(self, finish: float = FINISH_S, start: float = 0.0) -> float:
        """[m] race-line distance from the crossing of the centre line's ``start`` to
        that of ``finish`` (arc lengths of the centre line; default the env's
        standing-start lap, 0 to 3900 m), in (0, length]."""
        d = (self.s_at_centre(finish) - self.s_at_centre(start)) % self.length
        return d if d > 0.0 else self.length

    @property
    def centre(self) -> tuple[np.ndarray, np.ndarray]:
        """[m] (x, y) of the centre-line samples whose normals the line is on."""
        h = self.centre_heading
        return self.x + self.alpha * np.sin(h), self.y - self.alpha * np.cos(h)

    def resample(self, spacing: float = 1.0) -> dict:
        """The line at a uniform spacing of its own arc length.

        Args:
            spacing: [m] target spacing; the actual one is ``length / M`` with
                ``M = round(length / spacing)``.

        Returns:
            dict of float64 arrays [M]: ``s`` (0, length / M, ...), ``x, y, heading,
            curvature`` (from the periodic cubic spline through the samples),
            ``alpha`` and ``centre_s`` (interpolated linearly), and ``length``
            (scalar).
        """
        if not (spacing > 0.0 and math.isfinite(spacing)):
            raise RaceLineError(f"spacing must be a positive number, got {spacing!r}")
        spl, knots, s_knots = _closed_spline(self.x, self.y)
        m = max(int(round(self.length / spacing)), 8)
        s_out = np.arange(m) * (self.length / m)
        u = np.interp(s_out, s_knots, knots)
        xy, d1, d2 = spl(u), spl(u, 1), spl(u, 2)
        ext_a = np.append(self.alpha, self.alpha[0])
        ext_c = np.append(self.centre_s, self.centre_length)
        return {
            "s": s_out,
            "x": xy[:, 0],
            "y": xy[:, 1],
            "heading": np.arctan2(d1[:, 1], d1[:, 0]),
            "curvature": _spline_curvature(d1, d2),
            "alpha": np.interp(u, knots, ext_a),
            "centre_s": np.interp(u, knots, ext_c) % ext_c[-1],
            "length": float(self.length),
        }

    def as_track(self, track: trk.Track, spacing: float = 1.0) -> trk.Track:
        """The race line as a `Track` (its centre line is the race line).

        Resampled uniformly along the line (`resample`); the road, border, side and
        barrier widths and the surfaces come from ``track`` at each point's
        centre-line normal, shifted by ``alpha`` (measured along the centre line's
        normal, not the race line's: exact where the two are parallel, an
        approximation where the line crosses the road at an angle). Widths are
        floored at 1 mm. Unlike a loaded track, the first sample is where the line
        crosses the start normal, not (0, 0) with heading 0.
        """
        r = self.resample(spacing)
        a = to_numpy64(track)
        cs = r["centre_s"]
        ds = float(a["length"]) / a["x"].shape[0]

        def at(key):
            v = a[key]
            return np.interp(cs, np.arange(v.shape[0] + 1) * ds, np.append(v, v[0]))

        alpha = r["alpha"]
        out = {k: r[k] for k in ("s", "x", "y", "heading", "curvature", "length")}
        for key in trk.ARRAY_FIELDS:
            if key not in out:
                out[key] = at(key)
        out["width_left"] = np.maximum(out["width_left"] - alpha, 1e-3)
        out["width_right"] = np.maximum(out["width_right"] + alpha, 1e-3)
        out["barrier_left"] = out["barrier_left"] - alpha
        out["barrier_right"] = out["barrier_right"] + alpha
        return trk.from_arrays(out, f"{track.name}-raceline", self.name)


def to_numpy64(track) -> dict:
    """A `Track`'s arrays (or a dict of them, e.g. `track.sample_pieces`) as float64."""
    if isinstance(track, trk.Track):
        track = trk.to_numpy(track)
    return {k: np.asarray(v, dtype=np.float64) for k, v in track.items()}


def _closed_spline(x: np.ndarray, y: np.ndarray):
    """Periodic cubic spline through a closed polyline, parametrised by chord length.

    Returns:
        (spline, knots [N + 1], s_knots [N + 1]): the spline of (x, y), its knot
        parameters and the arc length at each knot (5-point Gauss per interval).
    """
    p = np.stack([x, y], 1)
    chord = np.hypot(*(np.roll(p, -1, axis=0) - p).T)
    if np.any(chord < 1e-9):
        raise RaceLineError("repeated consecutive points on the line")
    knots = np.concatenate([[0.0], np.cumsum(chord)])
    spl = CubicSpline(knots, np.vstack([p, p[:1]]), bc_type="periodic")
    mid, half = 0.5 * (knots[1:] + knots[:-1]), 0.5 * chord
    q = mid[:, None] + half[:, None] * _GAUSS_X[None, :]
    d1 = spl(q.ravel(), 1)
    speed = np.hypot(d1[:, 0], d1[:, 1]).reshape(q.shape)
    seg = (speed * _GAUSS_W[None, :]).sum(1) * half
    return spl, knots, np.concatenate([[0.0], np.cumsum(seg)])


def _spline_curvature(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    return (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.hypot(
        d1[:, 0], d1[:, 1]
    ) ** 3


def curvature_energy(x, y) -> float:
    """[1/m] ``integral of kappa^2 ds`` of the closed curve through the points.

    The curve is the periodic cubic spline through the points (chord-length
    parameter); the integral uses 5-point Gauss quadrature on every interval. Use it
    on a track's centre line (``track.x, track.y``) and on a race line alike.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    spl, knots, _ = _closed_spline(x, y)
    mid, half = 0.5 * (knots[1:] + knots[:-1]), 0.5 * np.diff(knots)
    q = (mid[:, None] + half[:, None] * _GAUSS_X[None, :]).ravel()
    d1, d2 = spl(q, 1), spl(q, 2)
    k = _spline_curvature(d1, d2)
    speed = np.hypot(d1[:, 0], d1[:, 1])
    w = (half[:, None] * _GAUSS_W[None, :]).ravel()
    return float(np.sum(k * k * speed * w))


def discrete_curvature(cx, cy, nx, ny, alpha, per_metre: bool = False):
    """Curvature of the line ``c + alpha n`` at each sample and its Jacobian.

    Args:
        cx, cy: [m] centre points [N]; nx, ny: unit normals [N]; alpha: [m] [N].
        per_metre: return ``r_i = kappa_i sqrt(w_i)`` instead of ``kappa_i``, with
            ``w_i = |p_{i+1} - p_{i-1}| / 2`` the line's length per sample, so that
            ``sum r_i^2`` is ``integral of kappa^2 ds`` along the line.

    Returns:
        (r [N], (lo, di, up) [N] each): ``kappa`` (1/m) or ``r`` (1/sqrt(m)), and
        its derivatives ``d r_i / d alpha_{i-1}``, ``d alpha_i``, ``d alpha_{i+1}``
        (cyclic).
    """
    px, py = cx + alpha * nx, cy + alpha * ny
    ax, ay = np.roll(px, 1), np.roll(py, 1)  # p_{i-1}
    bx, by = np.roll(px, -1), np.roll(py, -1)  # p_{i+1}
    ux, uy = 0.5 * (bx - ax), 0.5 * (by - ay)
    wx, wy = bx - 2.0 * px + ax, by - 2.0 * py + ay
    u2 = ux * ux + uy * uy
    if np.any(u2 <= 0.0):
        raise RaceLineError("two samples of the line coincide (a degenerate corridor)")
    un = np.sqrt(u2)
    den = u2 * un
    kappa = (ux * wy - uy * wx) / den
    # d kappa / d u and d kappa / d w
    gux = wy / den - 3.0 * kappa * ux / u2
    guy = -wx / den - 3.0 * kappa * uy / u2
    gwx, gwy = -uy / den, ux / den
    nxm, nym = np.roll(nx, 1), np.roll(ny, 1)
    nxp, nyp = np.roll(nx, -1), np.roll(ny, -1)
    lo = (-0.5 * gux + gwx) * nxm + (-0.5 * guy + gwy) * nym
    di = -2.0 * (gwx * nx + gwy * ny)
    up = (0.5 * gux + gwx) * nxp + (0.5 * guy + gwy) * nyp
    if not per_metre:
        return kappa, (lo, di, up)
    # r = kappa sqrt(|u|): d r = sqrt(|u|) d kappa + kappa / (2 sqrt(|u|)) d |u|,
    # d |u| = (u / |u|) . d u, d u = (d p_{i+1} - d p_{i-1}) / 2.
    sw = np.sqrt(un)
    c = kappa / (2.0 * sw)
    tx, ty = ux / un, uy / un
    lo = sw * lo - c * 0.5 * (tx * nxm + ty * nym)
    di = sw * di
    up = sw * up + c * 0.5 * (tx * nxp + ty * nyp)
    return kappa * sw, (lo, di, up)


def _cyclic_tridiag(lo, di, up) -> sp.csr_matrix:
    n = di.shape[0]
    i = np.arange(n)
    rows = np.concatenate([i, i, i])
    cols = np.concatenate([(i - 1) % n, i, (i + 1) % n])
    return sp.csr_matrix((np.concatenate([lo, di, up]), (rows, cols)), shape=(n, n))


def _interleave(n: int) -> np.ndarray:
    """The order 0, n-1, 1, n-2, 2, ...: a cyclic band of half width b becomes a
    plain band of half width 2 b (the two ends of the loop sit side by side)."""
    order = np.empty(n, dtype=np.int64)
    order[0::2] = np.arange((n + 1) // 2)
    order[1::2] = n - 1 - np.arange(n // 2)
    return order


class _SymSolver:
    """Solves ``(H + diag(d)) x = r`` for a sparse symmetric H and many d > 0.

    When H is a cyclic band (entries only within ``band`` of the diagonal, modulo
    n), it is reordered by `_interleave` and factored by banded Cholesky (LAPACK
    pbtrf, O(n band^2)); otherwise by sparse LU.
    """

    def __init__(self, hess, band: int = 8):
        hess = sp.coo_matrix(hess)
        n = hess.shape[0]
        self.n = n
        dist = np.abs(hess.row - hess.col)
        cyc = np.minimum(dist, n - dist) if dist.size else dist
        self.banded = n > 4 * band and (cyc.size == 0 or int(cyc.max()) <= band)
        if self.banded:
            order = _interleave(n)
            pos = np.empty(n, dtype=np.int64)
            pos[order] = np.arange(n)
            i, j = pos[hess.row], pos[hess.col]
            keep = i <= j
            u = int(np.max(j[keep] - i[keep])) if np.any(keep) else 0
            ab = np.zeros((u + 1, n))
            np.add.at(ab, (u + i[keep] - j[keep], j[keep]), hess.data[keep])
            self.order, self.u, self.ab = order, u, ab
        else:
            self.hess = sp.csc_matrix(hess)

    def factor(self, d: np.ndarray):
        if self.banded:
            ab = self.ab.copy()
            ab[self.u] += d[self.order]
            c = cholesky_banded(ab, lower=False, check_finite=False)
            order = self.order

            def solve(r):
                out = np.empty_like(r)
                out[order] = cho_solve_banded((c, False), r[order], check_finite=False)
                return out

            return solve
        return splu((self.hess + sp.diags(d)).tocsc()).solve


def box_qp(hess, g, lb, ub, x0=None, tol=1e-9, gap_tol=1e-14, max_iter=100):
    """Solve ``min 1/2 x'Hx + g'x`` s.t. ``lb <= x <= ub`` (H sparse, PSD).

    A primal-dual interior-point method with Mehrotra's predictor-corrector; each
    Newton system ``(H + Z_l/S_l + Z_u/S_u) dx = r`` is one sparse factorisation
    (banded Cholesky for a cyclic band such as the race line's, see `_SymSolver`).

    Args:
        hess: [n, n] scipy sparse symmetric positive semi-definite matrix H.
        g: [n] linear term. lb, ub: [n] finite bounds with ``lb < ub``.
        x0: [n] optional start, moved strictly inside the box.
        tol: tolerance on the stationarity residual ``H x + g - z_l + z_u``
            (relative to 1 + the largest of ``|g|, |H x|, |z|``), after scaling
            H's largest diagonal entry to 1.
        gap_tol: tolerance on the mean complementarity ``s z`` (scaled likewise):
            small, since a bound whose multiplier ``z`` is small (a weakly active
            bound, e.g. everywhere on a circle track) is only met to ``s z / z``.
        max_iter: iteration cap.

    Returns:
        x [n], the minimiser (inside the box up to round-off: clip if it matters).

    Raises:
        RaceLineError: bounds that are not finite or ``lb >= ub`` somewhere, or no
            convergence within ``max_iter``.
    """
    g = np.asarray(g, dtype=np.float64)
    lb = np.asarray(lb, dtype=np.float64)
    ub = np.asarray(ub, dtype=np.float64)
    n = g.shape[0]
    if not (np.all(np.isfinite(lb)) and np.all(np.isfinite(ub)) and np.all(ub > lb)):
        raise RaceLineError("box_qp: bounds must be finite with lb < ub")
    # Scale the problem so that the largest diagonal entry of H is 1.
    hess = sp.csr_matrix(hess)
    c = float(np.max(np.abs(hess.diagonal())))
    c = c if c > 0.0 else 1.0
    hess, g = hess / c, g / c
    lin = _SymSolver(hess)
    width = ub - lb
    x = 0.5 * (lb + ub) if x0 is None else np.asarray(x0, dtype=np.float64).copy()
    x = np.clip(x, lb + 0.05 * width, ub - 0.05 * width)
    sl, su = x - lb, ub - x
    zl = np.full(n, 1e-2)
    zu = np.full(n, 1e-2)
    best, best_x = np.inf, x

    def step_len(v, dv):
        neg = dv < 0.0
        if not np.any(neg):
            return 1.0
        return min(1.0, float(np.min(-v[neg] / dv[neg])))

    for _ in range(max_iter):
        hx = hess @ x
        rd = hx + g - zl + zu
        mu = (sl @ zl + su @ zu) / (2 * n)
        big = max(np.max(np.abs(v)) for v in (g, hx, zl, zu))
        merit = max(float(np.max(np.abs(rd))) / (1.0 + big), mu * tol / gap_tol)
        if merit < best:
            best, best_x = merit, x
        if merit <= tol:
            return x
        solve_k = lin.factor(zl / sl + zu / su + 1e-14)

        def solve(rl, ru, solve_k=solve_k, sl=sl, su=su, zl=zl, zu=zu, rd=rd):
            dx = solve_k(-rd + rl / sl - ru / su)
            return dx, (rl - zl * dx) / sl, (ru + zu * dx) / su

        # predictor (affine scaling)
        dx, dzl, dzu = solve(-sl * zl, -su * zu)
        ap = min(step_len(sl, dx), step_len(su, -dx))
        ad = min(step_len(zl, dzl), step_len(zu, dzu))
        gap_aff = (sl + ap * dx) @ (zl + ad * dzl) + (su - ap * dx) @ (zu + ad * dzu)
        sigma = (gap_aff / (2 * n) / mu) ** 3
        # corrector
        rl = sigma * mu - sl * zl - dx * dzl
        ru = sigma * mu - su * zu + dx * dzu
        dx, dzl, dzu = solve(rl, ru)
        ap = 0.99 * min(step_len(sl, dx), step_len(su, -dx))
        ad = 0.99 * min(step_len(zl, dzl), step_len(zu, dzu))
        x = x + ap * dx
        sl = np.maximum(x - lb, 1e-300)
        su = np.maximum(ub - x, 1e-300)
        zl = zl + ad * dzl
        zu = zu + ad * dzu
    if best <= math.sqrt(tol):  # stalled close to the optimum (round-off)
        return best_x
    raise RaceLineError(
        f"box_qp: no convergence in {max_iter} iterations (best residual {best:.2e})"
    )


def _margins(margin) -> tuple[float, float]:
    if margin is None:
        margin = DEFAULT_MARGIN
    if np.ndim(margin) == 0:
        ml = mr = float(margin)
    else:
        vals = tuple(float(m) for m in margin)
        if len(vals) != 2:
            raise RaceLineError(
                f"margin must be a number or (left, right), got {margin!r}"
            )
        ml, mr = vals
    for side, m in (("left", ml), ("right", mr)):
        if not (math.isfinite(m) and m >= 0.0):
            raise RaceLineError(f"margin ({side}) must be a number >= 0 m, got {m!r}")
    return ml, mr


def objective(line_or_alpha, track=None, per_metre: bool = True) -> float:
    """The optimised objective of a `RaceLine` or of offsets ``alpha`` on ``track``.

    ``per_metre``: ``sum_i kappa_i^2 w_i`` [1/m] (``integral of kappa^2 ds`` along
    the line, central differences); else Heilmeier's ``sum_i kappa_i^2`` [1/m^2].
    """
    if isinstance(line_or_alpha, RaceLine):
        alpha = line_or_alpha.alpha
        cx, cy = line_or_alpha.centre
        h = line_or_alpha.centre_heading
    else:
        a = to_numpy64(track)
        alpha, cx, cy, h = np.asarray(line_or_alpha), a["x"], a["y"], a["heading"]
    r, _ = discrete_curvature(cx, cy, -np.sin(h), np.cos(h), alpha, per_metre)
    return float(r @ r)


def min_curvature(
    track: trk.Track,
    margin=None,
    iterations: int = 50,
    tol: float = 1e-3,
    alpha0=None,
    per_metre: bool = True,
) -> RaceLine:
    """The minimum-curvature race line of a closed track (see the module docstring).

    Args:
        track: any closed `Track` (brondehach, a TORCS XML, a TUMFTM CSV, `circle`,
            `stadium`, ...).
        margin: [m] distance kept between the line and each road edge: a number for
            both sides or ``(left, right)``; default ``DEFAULT_MARGIN``, half the
            car's body width (1.94 m, `cars.CAR7`) plus ``SAFETY`` (0.5 m) = 1.47 m.
        iterations: most linearisations (QPs) to solve; 1 is Heilmeier's single QP.
        tol: [m] stop when a step moves no sample by more than this.
        alpha0: [m] optional starting line [N] (clipped into the corridor);
            default the centre line (clipped likewise).
        per_metre: minimise ``integral of kappa^2 ds`` along the line (each
            sample's squared curvature weighted by the line's length there, the
            default); ``False`` minimises Heilmeier's unweighted ``sum_i kappa_i^2``
            over the normals, which undercounts the outside of a tight turn (its
            samples are further apart) and so draws the line wider there.

    Returns:
        The `RaceLine`.

    Raises:
        RaceLineError: a negative or non-finite margin, or margins that leave no room
            at some sample (their sum not below the road's width there: the message
            gives the first such arc length and widths), or ``iterations < 1``.
    """
    ml, mr = _margins(margin)
    if int(iterations) < 1:
        raise RaceLineError(f"iterations must be >= 1, got {iterations!r}")
    a = to_numpy64(track)
    name = getattr(track, "name", "track")
    cx, cy, h = a["x"], a["y"], a["heading"]
    wl, wr = a["width_left"], a["width_right"]
    lower, upper = -wr + mr, wl - ml
    bad = np.flatnonzero(upper - lower <= 1e-6)
    if bad.size:
        i = int(bad[0])
        raise RaceLineError(
            f"{name}: margins of {ml:g} m (left) + {mr:g} m (right) leave no room "
            f"for the race line at s = {a['s'][i]:.1f} m (road half widths "
            f"{wl[i]:.2f} m left, {wr[i]:.2f} m right; {bad.size} of {wl.size} "
            "samples): the margin must be below half the road's width"
        )
    nx, ny = -np.sin(h), np.cos(h)
    start = 0.0 if alpha0 is None else np.asarray(alpha0, dtype=np.float64)
    if np.shape(start) not in ((), lower.shape) or not np.all(np.isfinite(start)):
        raise RaceLineError(f"alpha0 must be {lower.shape[0]} finite offsets")
    alpha = np.clip(start, lower, upper)

    def cost(al):
        r, _ = discrete_curvature(cx, cy, nx, ny, al, per_metre)
        return float(r @ r)

    f = cost(alpha)
    done = False
    it = 0
    for it in range(1, int(iterations) + 1):  # noqa: B007 (used after the loop)
        r, (lo, di, up) = discrete_curvature(cx, cy, nx, ny, alpha, per_metre)
        jac = _cyclic_tridiag(lo, di, up)
        hess = (jac.T @ jac).tocsc()
        g = jac.T @ r
        d = box_qp(hess, g, lower - alpha, upper - alpha, x0=np.zeros_like(alpha))
        d = np.clip(alpha + d, lower, upper) - alpha
        t = 1.0
        while True:
            trial = alpha + t * d
            f_trial = cost(trial)
            if f_trial <= f or t < 1e-3:
                break
            t *= 0.5
        moved = float(np.max(np.abs(trial - alpha)))
        if f_trial <= f:
            alpha, f = trial, f_trial
        if moved <= tol or f_trial > f:
            done = moved <= tol
            break
    px, py = cx + alpha * nx, cy + alpha * ny
    spl, knots, s_knots = _closed_spline(px, py)
    d1, d2 = spl(knots[:-1], 1), spl(knots[:-1], 2)
    return RaceLine(
        centre_s=a["s"],
        centre_length=float(a["length"]),
        centre_heading=h,
        alpha=alpha,
        x=px,
        y=py,
        s=s_knots[:-1],
        heading=np.arctan2(d1[:, 1], d1[:, 0]),
        curvature=_spline_curvature(d1, d2),
        length=float(s_knots[-1]),
        lower=lower,
        upper=upper,
        margin=(ml, mr),
        iterations=it,
        converged=done,
        name=f"{name} race line",
    )
