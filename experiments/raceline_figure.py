"""Figure of brondehach's minimum-curvature race line (a4wd_jax.raceline).

    python experiments/raceline_figure.py [--track NAME] [--margin M] [--out PNG]

Left: the road (edges), the centre line and the race line, with the start and the
standing-start lap's finish (where the race line crosses the centre line's
s = 3900 m). Right: curvature against the centre line's arc length for both lines,
and the race line's lateral offset in its corridor (edges less the margin).
Prints the figures quoted in docs/tracks_and_lidar.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from a4wd_jax import raceline as rl  # noqa: E402
from a4wd_jax import track as tk  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="brondehach", help="name or path of a track")
    ap.add_argument("--margin", type=float, default=rl.DEFAULT_MARGIN, help="[m]")
    ap.add_argument("--out", default=str(ROOT / "docs" / "raceline_brondehach.png"))
    args = ap.parse_args(argv)

    trk = tk.load(args.track)
    t0 = time.perf_counter()
    line = rl.min_curvature(trk, margin=args.margin)
    wall = time.perf_counter() - t0
    a = rl.to_numpy64(trk)
    e_centre = rl.curvature_energy(a["x"], a["y"])
    e_exact = float(np.sum(a["curvature"] ** 2) * float(trk.spacing))
    e_line = line.curvature_energy()
    finish = min(rl.FINISH_S, 0.999 * float(trk.length))
    s_fin = line.s_at_centre(finish)
    print(
        f"{trk.name}: {trk.n} samples, margin {args.margin:.2f} m, "
        f"{line.iterations} QPs in {wall:.2f} s (converged: {line.converged})\n"
        f"  integral kappa^2 ds: centre line {e_centre:.4f} 1/m "
        f"(exact from its pieces {e_exact:.4f}), race line {e_line:.4f} 1/m, "
        f"ratio {e_centre / e_line:.2f}\n"
        f"  length: centre {float(trk.length):.2f} m, race line {line.length:.2f} m; "
        f"the race line crosses centre s = {finish:g} m at its s = {s_fin:.2f} m "
        f"(standing-start lap on the line: {line.lap_distance(finish):.2f} m)"
    )

    xl, yl, xr, yr = (np.asarray(v, np.float64) for v in tk.edges(trk))
    fig = plt.figure(figsize=(14, 7.5), layout="constrained")
    gs = fig.add_gridspec(2, 2, width_ratios=(1.1, 1.0))
    ax = fig.add_subplot(gs[:, 0])
    road = np.concatenate([np.stack([xl, yl], 1), np.stack([xr, yr], 1)[::-1]])
    ax.fill(road[:, 0], road[:, 1], color="0.88", lw=0)
    for ex, ey in ((xl, yl), (xr, yr)):
        ax.plot(np.append(ex, ex[0]), np.append(ey, ey[0]), color="0.45", lw=0.6)
    ax.plot(a["x"], a["y"], "--", color="0.3", lw=0.7, label="centre line")
    ax.plot(
        np.append(line.x, line.x[0]),
        np.append(line.y, line.y[0]),
        color="tab:red",
        lw=1.1,
        label="minimum-curvature line",
    )
    xf = np.interp(s_fin, line.s, line.x)
    yf = np.interp(s_fin, line.s, line.y)
    ax.plot(line.x[0], line.y[0], "o", color="k", ms=5, label="start (s = 0)")
    ax.plot(
        xf, yf, "s", color="tab:blue", ms=5, label=f"finish (centre s = {finish:g} m)"
    )
    ax.set_aspect("equal")
    # Inset: 160 m around the race line's tightest point.
    i = int(np.argmax(np.abs(line.curvature)))
    ins = ax.inset_axes((0.37, 0.15, 0.4, 0.22))
    ins.fill(road[:, 0], road[:, 1], color="0.88", lw=0)
    for ex, ey in ((xl, yl), (xr, yr)):
        ins.plot(ex, ey, color="0.45", lw=0.6)
    ins.plot(a["x"], a["y"], "--", color="0.3", lw=0.7)
    ins.plot(line.x, line.y, color="tab:red", lw=1.2)
    ins.set_xlim(line.x[i] - 80.0, line.x[i] + 80.0)
    ins.set_ylim(line.y[i] - 48.0, line.y[i] + 48.0)
    ins.set_aspect("equal")
    ins.tick_params(labelsize=7)
    ins.set_title(f"near s = {line.centre_s[i]:.0f} m", fontsize=8)
    ax.indicate_inset_zoom(ins, edgecolor="0.3")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(
        f"{trk.name}: race line, margin {args.margin:.2f} m to each edge\n"
        f"integral kappa^2 ds {e_line:.3f} vs centre line {e_centre:.3f} 1/m "
        f"(x{e_centre / e_line:.2f} lower)",
        fontsize=10,
    )

    ak = fig.add_subplot(gs[0, 1])
    ak.plot(a["s"], a["curvature"], color="0.45", lw=0.6, label="centre line")
    ak.plot(line.centre_s, line.curvature, color="tab:red", lw=1.0, label="race line")
    ak.set_ylabel("curvature [1/m] (+ left)")
    ak.legend(fontsize=8)
    ak.grid(alpha=0.3)

    aa = fig.add_subplot(gs[1, 1], sharex=ak)
    aa.fill_between(line.centre_s, line.lower, line.upper, color="0.9", lw=0)
    aa.plot(line.centre_s, a["width_left"], color="0.45", lw=0.6)
    aa.plot(line.centre_s, -a["width_right"], color="0.45", lw=0.6)
    aa.plot(line.centre_s, line.alpha, color="tab:red", lw=1.0)
    aa.axvline(finish, color="tab:blue", lw=0.8, ls=":")
    aa.set_xlabel("centre-line arc length s [m]")
    aa.set_ylabel("lateral offset alpha [m] (+ left)")
    aa.grid(alpha=0.3)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
