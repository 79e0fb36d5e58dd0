"""Figures: the track map (road edges, start line, turn numbers, a coloured line).

Matplotlib with the Agg backend (no display needed); numpy and the geometry modules.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from a4wd_jax.analysis import detect_corners  # noqa: E402
from a4wd_jax.track import Track, to_numpy  # noqa: E402


def detect_turns(
    track: Track,
    threshold: float = 1.0 / 250.0,
    smooth: float = 30.0,
    min_turn: float = 0.35,
    merge_gap: float = 40.0,
) -> list[tuple[float, float, float]]:
    """Turns found from the curvature, numbered in driving order from the start line.

    The rule is :func:`a4wd_jax.analysis.detect_corners`'s: the curvature is
    smoothed with a periodic moving average, regions where its magnitude exceeds
    ``threshold`` are kept, regions of the same sign less than ``merge_gap`` apart
    are merged, and a region counts as a turn when it turns the car by at least
    ``min_turn``.

    Args:
        track: the track.
        threshold: [1/m] smoothed |curvature| above which the road is turning.
        smooth: [m] width of the moving average.
        min_turn: [rad] smallest net heading change of a turn.
        merge_gap: [m] gap below which two same-direction regions are one turn.

    Returns:
        One ``(s_start, s_apex, s_end)`` tuple in metres per turn; ``s_apex`` is where
        the smoothed |curvature| peaks.
    """
    a = to_numpy(track)
    corners = detect_corners(
        a["curvature"], float(a["length"]), threshold, smooth, min_turn, merge_gap
    )
    return [(c.start, c.apex, c.end) for c in corners]


def track_map(
    track: Track,
    path: str | Path | None = None,
    values: np.ndarray | None = None,
    line_xy: tuple[np.ndarray, np.ndarray] | None = None,
    label: str = "",
    title: str | None = None,
    cmap: str = "viridis",
    turns: bool = True,
    ax=None,
):
    """Draw the track: road edges, start line, turn numbers, an optional coloured line.

    Args:
        track: the track.
        path: PNG file to write (folders are created); None writes nothing.
        values: [M] values (e.g. speed) colouring a line: along ``line_xy`` if given,
            else along the centre line at the track's samples (M = N).
        line_xy: ([M], [M]) [m] positions of the coloured line, e.g. a driven lap.
        label: colour bar label, e.g. ``"speed [m/s]"``.
        title: figure title (default: the track's name and length).
        cmap: matplotlib colour map of the line.
        turns: number the turns found by `detect_turns`.
        ax: axes to draw into; None makes a new figure.

    Returns:
        The matplotlib Figure.
    """
    a = to_numpy(track)
    h = a["heading"]
    nx, ny = -np.sin(h), np.cos(h)
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    else:
        fig = ax.figure

    def closed(v):
        return np.append(v, v[0])

    x, y = a["x"], a["y"]
    for w, sgn in ((a["width_left"], 1.0), (a["width_right"], -1.0)):
        ax.plot(closed(x + sgn * nx * w), closed(y + sgn * ny * w), color="0.2", lw=0.8)
    for b, sgn in ((a["barrier_left"], 1.0), (a["barrier_right"], -1.0)):
        ax.plot(
            closed(x + sgn * nx * b), closed(y + sgn * ny * b), color="0.75", lw=0.5
        )
    if values is not None:
        values = np.asarray(values, dtype=np.float64)
        if line_xy is None:
            lx, ly = x, y
        else:
            lx, ly = (np.asarray(v, dtype=np.float64) for v in line_xy)
        if values.shape != lx.shape:
            raise ValueError(f"values has shape {values.shape}, the line {lx.shape}")
        pts = np.stack([lx, ly], axis=1)
        segs = np.stack([pts[:-1], pts[1:]], axis=1)
        lc = LineCollection(segs, cmap=cmap, linewidths=2.5)
        lc.set_array(0.5 * (values[:-1] + values[1:]))
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, shrink=0.7, label=label)
    else:
        ax.plot(closed(x), closed(y), color="0.6", lw=0.5, ls="--")
    # Start line across the road at s = 0, with an arrow for the driving direction.
    wl, wr = a["width_left"][0], a["width_right"][0]
    ax.plot(
        [x[0] + nx[0] * wl, x[0] - nx[0] * wr],
        [y[0] + ny[0] * wl, y[0] - ny[0] * wr],
        color="red",
        lw=2.5,
    )
    k = min(30, track.n - 1)
    ax.annotate(
        "",
        xy=(x[k], y[k]),
        xytext=(x[0], y[0]),
        arrowprops=dict(arrowstyle="->", color="red", lw=1.5),
    )
    ax.text(x[0], y[0], "  start", color="red", fontsize=8, ha="left", va="bottom")
    if turns:
        ds = float(a["length"]) / track.n
        for num, (_, apex, _) in enumerate(detect_turns(track), start=1):
            i = int(round(apex / ds)) % track.n
            # Number on the outside of the turn, clear of the barrier.
            side = -np.sign(a["curvature"][i]) or 1.0
            off = (a["barrier_left"][i] if side > 0 else a["barrier_right"][i]) + 14.0
            ax.text(
                x[i] + side * nx[i] * off,
                y[i] + side * ny[i] * off,
                f"T{num}",
                fontsize=9,
                ha="center",
                va="center",
                color="navy",
                weight="bold",
            )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    length = float(a["length"])
    ax.set_title(title if title is not None else f"{track.name} ({length:.1f} m)")
    ax.grid(True, lw=0.3, alpha=0.5)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, bbox_inches="tight")
    return fig
