"""The study's figures: ``python -m a4wd_jax.report RUN_DIR [--compare ...]``.

Each source is a run directory or a telemetry ``.npz``. For a run directory the lap
is ``RUN_DIR/evaluation/lap_0.npz`` (written by :mod:`a4wd_jax.evaluate`) if it
exists, else the latest deterministic lap of training (``evals/step_*.npz``); the
track from ``config.json``, the car from the lap file (else ``config.json``) and the
learning curve from ``metrics.csv``. For a ``.npz`` the track is ``--track`` (default
brondehach) and the car is the name the file records (``active``, ``passive`` or
``fixed_split``; :func:`a4wd_jax.analysis.load_telemetry`); a file written before the
name was recorded counts as passive when it has a ``gear`` channel, else as active.
Any mix of the three cars can be compared.

Writes to ``--out`` (default ``RUN_DIR/analysis`` or ``<npz folder>/analysis``):

* ``lap_<label>.png``: the full lap against distance: steering, the four net wheel
  torques, speed with the four wheel speeds, track position; turns shaded;
* ``gg.png``: the GG-diagram of every source overlaid, with its envelope;
* ``phases.png``: combined g per corner phase (mean and 90th percentile) per source;
* ``turns/<turn>.png``: each turn zoomed: speed, steering, wheel torques, combined g;
* ``map_speed_<label>.png``, ``map_torque_<label>.png``: the track coloured by speed
  and by the left-right torque difference ``(FL + RL) - (FR + RR)``;
* ``learning_curve.png``: explored and exploited lap times against env steps (run
  directories only);
* with ``--qss``, each lap figure's speed panel also shows the car's quasi-steady-state
  lap on the race line (:func:`a4wd_jax.qss.qss_telemetry`) and
  ``analysis.json`` the lap's ratio to it;
* ``analysis.json``: the numbers behind every figure (:func:`a4wd_jax.analysis.analyse`
  per source, the per-phase combined-g gain of the first source over each other one,
  the learning-curve milestones, the turn table, the figure files).

Colours: FL blue, FR orange, RL green, RR red in every figure; sources in black,
purple, brown, olive, with solid, dashed, dotted lines.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from a4wd_jax import analysis as an  # noqa: E402
from a4wd_jax import cars, plots, qss, raceline, rundir, xla_cache  # noqa: E402
from a4wd_jax import track as trk  # noqa: E402
from a4wd_jax.files import json_safe  # noqa: E402
from a4wd_jax.lap_results import lap_file  # noqa: E402

WHEEL_COLORS = {
    "FL": "tab:blue",
    "FR": "tab:orange",
    "RL": "tab:green",
    "RR": "tab:red",
}
RUN_COLORS = ("black", "tab:purple", "tab:brown", "tab:olive")
RUN_STYLES = ("-", "--", ":", "-.")
PHASE_COLORS = {
    "braking": "tab:red",
    "turn_in": "tab:orange",
    "mid_corner": "tab:cyan",
    "exit": "tab:green",
}
DPI = 110


@dataclass
class Source:
    """One lap to analyse and where it came from."""

    label: str
    path: Path
    telemetry: dict
    track: trk.Track
    car: str  # the car kind: "active" | "passive" | "fixed_split"
    run_dir: Path | None = None
    metrics: list[dict] = field(default_factory=list)


def _latest_lap(run_dir: Path) -> Path:
    """The lap a run directory stands for.

    ``evaluation/lap_0.npz`` (written by ``a4wd_jax.evaluate``) if present; else
    ``evaluation/best/lap_0.npz`` (the best policy's lap that ``experiments/study.py
    summarize`` commits with each campaign run); else the fastest finished
    deterministic evaluation lap of training (``evals/summary.jsonl``); else the
    latest evaluation lap.
    """
    for own in (run_dir / rundir.EVALUATION, run_dir / rundir.EVALUATION / "best"):
        if (own / lap_file(0)).exists():
            return own / lap_file(0)
    laps = sorted((run_dir / rundir.EVALS).glob(rundir.EVAL_LAPS))
    if not laps:
        raise FileNotFoundError(
            f"{run_dir}: no evaluation/lap_0.npz, evaluation/best/lap_0.npz or "
            f"evals/step_*.npz; run python -m a4wd_jax.evaluate {run_dir} first"
        )
    summary = run_dir / rundir.SUMMARY
    if summary.exists():
        finished = [
            rec
            for rec in map(json.loads, summary.read_text().splitlines())
            if rec.get("finished")
        ]
        if finished:
            best = min(finished, key=lambda rec: rec["lap_time"])
            path = run_dir / rundir.eval_lap(int(best["env_steps"]))
            if path.exists():
                return path
    return laps[-1]


def _read_metrics(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def load_source(spec: str, track: str = "brondehach", label: str | None = None):
    """A :class:`Source` from a run directory or a telemetry ``.npz``."""
    path = Path(spec)
    if path.is_dir():
        cfg = json.loads((path / rundir.CONFIG).read_text())
        lap = _latest_lap(path)
        # An older lap file records no car: the run's config names it.
        tel, car = an.load_telemetry(lap, fallback=cfg["car"])
        if car != cfg["car"]:
            raise ValueError(
                f"{lap}: a lap of the {car} car in a run of the {cfg['car']} car"
            )
        return Source(
            label=label or f"{car} ({path.name})",
            path=lap,
            telemetry=tel,
            track=trk.load(cfg["track"]),
            car=car,
            run_dir=path,
            metrics=_read_metrics(path / rundir.METRICS),
        )
    if not path.exists():
        raise FileNotFoundError(f"{spec}: neither a run directory nor a .npz file")
    tel, car = an.load_telemetry(path)
    cars.kind(car)  # a name this code does not know is an error, not a guess
    return Source(
        label=label or path.stem,
        path=path,
        telemetry=tel,
        track=trk.load(track),
        car=car,
    )


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in label).strip("_")


def _turns(src: Source):
    a = trk.to_numpy(src.track)
    return an.turns_for(src.track.name, a["curvature"], float(a["length"]))


def _shade_turns(ax, turns, top: bool = False):
    for t in turns:
        ax.axvspan(t.start, t.end, color="0.9", zorder=0)
        if top:
            ax.text(
                0.5 * (t.start + t.end),
                1.02,
                t.label,
                transform=ax.get_xaxis_transform(),
                ha="center",
                va="bottom",
                fontsize=8,
                color="navy",
                weight="bold",
            )


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------
# Figures


def fig_lap(src: Source, turns, path: Path, qss: dict | None = None) -> Path:
    """Steering, wheel torques, speeds and track position against distance (and the
    car's QSS speed profile, if given: :func:`a4wd_jax.qss.qss_telemetry`)."""
    t = src.telemetry
    s = np.asarray(t["episode_distance"], np.float64)
    net = an.net_torque(t)
    fig, axes = plt.subplots(4, 1, figsize=(14, 11), sharex=True)
    axes[0].plot(s, np.degrees(t["steer"]), color="black", lw=1)
    axes[0].set_ylabel("road-wheel steer [deg]\n(+ left)")
    for w, name in enumerate(an.WHEELS):
        axes[1].plot(s, net[:, w], color=WHEEL_COLORS[name], lw=0.9, label=name)
        axes[2].plot(
            s,
            t["wheel_speed"][:, w] * 3.6,
            color=WHEEL_COLORS[name],
            lw=0.7,
            label=name,
        )
    axes[1].set_ylabel("wheel torque\ndrive - brake [N m]")
    axes[1].legend(ncol=4, loc="upper right", fontsize=8)
    axes[2].plot(s, t["speed"] * 3.6, color="black", lw=1.4, label="CG speed")
    if qss is not None:
        axes[2].plot(
            qss["episode_distance"],
            qss["speed"] * 3.6,
            color="0.45",
            ls="--",
            lw=1.2,
            label=f"QSS {qss['lap_time'][-1]:.2f} s",
        )
    axes[2].set_ylabel("speed [km/h]")
    axes[2].legend(ncol=5, loc="upper right", fontsize=8)
    axes[3].plot(s, t["track_pos"], color="black", lw=1)
    axes[3].axhline(1.0, color="0.4", ls="--", lw=0.7)
    axes[3].axhline(-1.0, color="0.4", ls="--", lw=0.7)
    axes[3].set_ylabel("track position [-]\n(+1 left edge)")
    axes[3].set_xlabel("episode distance [m]")
    for i, ax in enumerate(axes):
        _shade_turns(ax, turns, top=i == 0)
        ax.grid(True, lw=0.3, alpha=0.6)
    lap = an.lap_summary(t)
    when = f"{lap['lap_time']:.2f} s" if lap["finished"] else "not finished"
    car = cars.kind(src.car).label
    fig.suptitle(f"{src.label} ({car}): {when}, {lap['distance']:.0f} m")
    return _save(fig, path)


def fig_gg(sources, results, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(8, 8))
    for i, (src, res) in enumerate(zip(sources, results, strict=True)):
        ay, axg = an.gg_points(src.telemetry)
        color = RUN_COLORS[i % len(RUN_COLORS)]
        ax.scatter(ay, axg, s=3, alpha=0.25, color=color)
        env = res["_envelope"]
        ax.plot(
            np.append(env["x"], env["x"][0]),
            np.append(env["y"], env["y"][0]),
            color=color,
            ls=RUN_STYLES[i % len(RUN_STYLES)],
            lw=2,
            label=f"{src.label}: envelope {env['area']:.2f} g$^2$",
        )
    ax.axhline(0, color="0.5", lw=0.5)
    ax.axvline(0, color="0.5", lw=0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("lateral acceleration a_y [g] (+ left)")
    ax.set_ylabel("longitudinal acceleration a_x [g] (+ drive)")
    ax.set_title("GG-diagram (points: agent steps; lines: max combined g per 10 deg)")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(True, lw=0.3, alpha=0.6)
    return _save(fig, path)


def fig_phases(sources, results, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(9, 5))
    n = len(sources)
    width = 0.8 / n
    x = np.arange(len(an.PHASES))
    for i, (src, res) in enumerate(zip(sources, results, strict=True)):
        mean = [res["phases"][p]["mean"] for p in an.PHASES]
        p90 = [res["phases"][p]["p90"] for p in an.PHASES]
        color = RUN_COLORS[i % len(RUN_COLORS)]
        pos = x - 0.4 + width * (i + 0.5)
        ax.bar(pos, mean, width, color=color, alpha=0.7, label=f"{src.label}: mean")
        ax.scatter(pos, p90, marker="_", s=300, color=color, label=f"{src.label}: p90")
    ax.set_xticks(x, [p.replace("_", "-") for p in an.PHASES])
    ax.set_ylabel("combined acceleration [g]")
    ax.set_title("combined g per corner phase, all turns")
    ax.legend(fontsize=8)
    ax.grid(True, axis="y", lw=0.3, alpha=0.6)
    return _save(fig, path)


def fig_turn(sources, results, turn_index: int, path: Path) -> Path:
    """One turn's window: speed, steering, wheel torques, combined g."""
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    turn = results[0]["_turns"][turn_index]
    for i, (src, res) in enumerate(zip(sources, results, strict=True)):
        labels = res["_labels"]
        sel = labels["turn"] == turn_index
        if not sel.any():
            continue
        t = src.telemetry
        s = np.asarray(t["s"], np.float64)[sel]
        style = RUN_STYLES[i % len(RUN_STYLES)]
        color = RUN_COLORS[i % len(RUN_COLORS)]
        axes[0].plot(s, t["speed"][sel] * 3.6, color=color, ls=style, label=src.label)
        axes[1].plot(s, np.degrees(t["steer"][sel]), color=color, ls=style)
        net = an.net_torque(t)[sel]
        for w, name in enumerate(an.WHEELS):
            axes[2].plot(
                s,
                net[:, w],
                color=WHEEL_COLORS[name],
                ls=style,
                lw=1,
                label=f"{name} ({src.label})" if i < 2 else None,
            )
        axes[3].plot(s, an.combined_g(t)[sel], color=color, ls=style)
        if i == 0:
            ph = labels["phase"][sel]
            for k, p in enumerate(an.PHASES):
                m = ph == k
                axes[3].scatter(
                    s[m],
                    an.combined_g(t)[sel][m],
                    s=10,
                    color=PHASE_COLORS[p],
                    label=p.replace("_", "-"),
                    zorder=3,
                )
    for ax in axes:
        ax.axvspan(turn["start"], turn["end"], color="0.92", zorder=0)
        ax.axvline(turn["apex"], color="0.5", ls=":", lw=0.8)
        ax.grid(True, lw=0.3, alpha=0.6)
    axes[0].set_ylabel("speed [km/h]")
    axes[0].legend(fontsize=8)
    axes[1].set_ylabel("road-wheel steer [deg]")
    axes[2].set_ylabel("wheel torque\ndrive - brake [N m]")
    axes[2].legend(ncol=4, fontsize=7)
    axes[3].set_ylabel("combined g [g]")
    axes[3].legend(ncol=4, fontsize=8, title=f"phases of {sources[0].label}")
    axes[3].set_xlabel("arc length from the start line [m]")
    fig.suptitle(
        f"{turn['label']} {turn['name']} ({turn['direction']}, {turn['group']}); "
        "grey: curvature region, dotted: geometric apex"
    )
    return _save(fig, path)


def _label_turns_on_map(ax, track, turns):
    a = trk.to_numpy(track)
    ds = float(a["length"]) / track.n
    nx, ny = -np.sin(a["heading"]), np.cos(a["heading"])
    for t in turns:
        i = int(round(t.apex / ds)) % track.n
        side = -1.0 if t.direction == "left" else 1.0  # outside of the turn
        off = (a["barrier_left"][i] if side > 0 else a["barrier_right"][i]) + 16.0
        ax.text(
            a["x"][i] + side * nx[i] * off,
            a["y"][i] + side * ny[i] * off,
            t.label,
            fontsize=10,
            ha="center",
            va="center",
            color="navy",
            weight="bold",
        )


def fig_maps(src: Source, turns, out: Path) -> list[Path]:
    t = src.telemetry
    net = an.net_torque(t)
    diff = (net[:, 0] + net[:, 2]) - (net[:, 1] + net[:, 3])
    paths = []
    for name, values, label, cmap in (
        ("speed", t["speed"] * 3.6, "speed [km/h]", "viridis"),
        (
            "torque",
            diff,
            "left - right wheel torque (FL+RL) - (FR+RR) [N m]",
            "coolwarm",
        ),
    ):
        fig = plots.track_map(
            src.track,
            None,
            values=np.asarray(values, np.float64),
            line_xy=(t["x"], t["y"]),
            label=label,
            title=f"{src.label}: {label.split(' [')[0]}",
            cmap=cmap,
            turns=False,
        )
        ax = fig.axes[0]
        if name == "torque":
            lim = float(np.max(np.abs(diff))) or 1.0
            ax.collections[-1].set_clim(-lim, lim)
        _label_turns_on_map(ax, src.track, turns)
        paths.append(_save(fig, out / f"map_{name}_{_slug(src.label)}.png"))
    return paths


def _column(rows, key) -> np.ndarray:
    out = []
    for r in rows:
        try:
            out.append(float(r.get(key, "nan")))
        except (TypeError, ValueError):
            out.append(float("nan"))
    return np.asarray(out)


def learning_curve(rows: list[dict]) -> dict:
    """Milestones of a run's metrics.csv (env steps of the first finished laps)."""
    steps = _column(rows, "env_steps")
    out = {"env_steps": float(steps[-1]) if steps.size else 0.0}
    for key in ("lap_time_explored_best", "lap_time_exploited"):
        v = _column(rows, key)
        ok = np.isfinite(v)
        out[f"first_{key}_step"] = float(steps[ok][0]) if ok.any() else None
        out[f"min_{key}"] = float(v[ok].min()) if ok.any() else None
    d = _column(rows, "eval_distance")
    out["max_eval_distance"] = float(np.nanmax(d)) if np.isfinite(d).any() else None
    return out


def fig_learning(sources, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(10, 5.5))
    ax2 = ax.twinx()
    for i, src in enumerate(sources):
        rows = src.metrics
        steps = _column(rows, "env_steps")
        color = RUN_COLORS[i % len(RUN_COLORS)]
        ax.plot(
            steps,
            _column(rows, "lap_time_explored"),
            color=color,
            alpha=0.4,
            lw=0.8,
            label=f"{src.label}: explored (mean)",
        )
        ax.plot(
            steps,
            _column(rows, "lap_time_explored_best"),
            color=color,
            lw=1.2,
            label=f"{src.label}: explored (best)",
        )
        ax.plot(
            steps,
            _column(rows, "lap_time_exploited"),
            color=color,
            lw=2,
            ls="--",
            marker="o",
            ms=3,
            label=f"{src.label}: exploited (deterministic)",
        )
        ax2.plot(
            steps,
            _column(rows, "eval_distance"),
            color=color,
            lw=1,
            ls=":",
            label=f"{src.label}: deterministic lap distance",
        )
    finished = any(
        np.isfinite(_column(src.metrics, k)).any()
        for src in sources
        for k in ("lap_time_explored", "lap_time_exploited")
    )
    if not finished:
        ax.text(0.5, 0.5, "no lap finished yet", transform=ax.transAxes, ha="center")
    ax.set_xlabel("env steps")
    ax.set_ylabel("lap time [s]")
    ax2.set_ylabel("deterministic lap distance [m] (dotted)")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=8, loc="best")
    ax.set_title("learning curve: explored (sampled actions) vs exploited laps")
    ax.grid(True, lw=0.3, alpha=0.6)
    return _save(fig, path)


def fig_seed_curves(
    bands: dict,
    path: Path,
    references: dict | None = None,
    title: str | None = None,
    marks: dict | None = None,
) -> Path:
    """Deterministic lap time and distance against env steps, per car the median
    over seeds (line) and their range (band); ``bands``: car -> ``{"lap_time":
    seed_band, "distance": seed_band}`` (:func:`a4wd_jax.analysis.seed_band`), with
    optionally ``"lap_points"``: each seed's ``(steps, lap times)``, drawn as dots.
    ``references``: car -> {label: lap time [s]} (e.g. its QSS and classical
    controller laps), drawn as horizontal lines in the car's colour. ``title``
    replaces the default one (which describes several seeds per car); ``marks``:
    label -> env steps, drawn as vertical lines (e.g. where a longer run resumed
    a shorter one)."""
    fig, (ax_t, ax_d) = plt.subplots(2, 1, figsize=(10, 7.5), sharex=True)
    for i, (car, b) in enumerate(bands.items()):
        color = RUN_COLORS[i % len(RUN_COLORS)]
        for ax, key in ((ax_t, "lap_time"), (ax_d, "distance")):
            band = b[key]
            med = np.where(np.isfinite(band["median"]), band["median"], np.nan)
            n = int(band["n"].max()) if band["n"].size else 0
            ax.plot(
                band["steps"],
                med,
                color=color,
                lw=1.6,
                label=f"{car} ({n} seed{'' if n == 1 else 's'})",
            )
            ax.fill_between(
                band["steps"], band["low"], band["high"], color=color, alpha=0.18, lw=0
            )
        for steps, laps in b.get("lap_points", ()):  # each seed's finished laps
            laps = np.asarray(laps, float)
            ok = np.isfinite(laps)
            ax_t.plot(np.asarray(steps)[ok], laps[ok], ".", color=color, ms=4)
        styles = ("--", ":", "-.")
        for j, (label, lap) in enumerate((references or {}).get(car, {}).items()):
            ax_t.axhline(
                lap, color=color, lw=1.0, ls=styles[j % 3], label=f"{car} {label}"
            )
    for label, steps in (marks or {}).items():
        for ax in (ax_t, ax_d):
            ax.axvline(steps, color="0.4", lw=0.8, ls="--")
        ax_t.annotate(
            label, (steps, 0.5), xycoords=("data", "axes fraction"),
            xytext=(-3, 0), textcoords="offset points", fontsize=8, color="0.3",
            ha="right", va="center", bbox=dict(fc="white", ec="none", alpha=0.8),
        )  # fmt: skip
    ax_t.set_ylabel("deterministic lap time [s]")
    default = (
        "median over seeds (line; a lap not finished counts as infinitely slow), "
        "range of the finished (band), each seed's finished laps (dots)"
    )
    ax_t.set_title(title or default, fontsize=9)
    ax_d.set_ylabel("deterministic lap distance [m]")
    ax_d.set_xlabel("env steps")
    for ax in (ax_t, ax_d):
        ax.grid(True, lw=0.3, alpha=0.6)
        ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


# ------------------------------------------------------------------------------------
# Driver


def _qss_profiles(sources) -> dict:
    """{(car, track name): QSS telemetry} of the sources' cars on their tracks."""
    lines, out = {}, {}
    for src in sources:
        key = (src.car, src.track.name)
        if key in out:
            continue
        if src.track.name not in lines:
            lines[src.track.name] = raceline.min_curvature(src.track)
        out[key] = qss.qss_telemetry(src.car, lines[src.track.name])
    return out


def write_report(
    specs: list[str],
    out: str | Path | None = None,
    track: str = "brondehach",
    labels: list[str] | None = None,
    qss: bool = False,
) -> dict:
    """Write every figure and ``analysis.json`` for the sources; return the JSON.

    With ``qss`` each source's lap figure also shows its car's QSS standing-start
    speed profile on the race line of its track, and ``analysis.json`` has the QSS
    lap time and the lap's ratio to it per source.
    """
    labels = list(labels or [])
    sources = [
        load_source(spec, track, labels[i] if i < len(labels) else None)
        for i, spec in enumerate(specs)
    ]
    first = Path(specs[0])
    out = (
        Path(out)
        if out
        else (first if first.is_dir() else first.parent) / rundir.ANALYSIS
    )
    out.mkdir(parents=True, exist_ok=True)
    turns = _turns(sources[0])
    results = []
    for src in sources:
        length = float(src.track.length)
        res = an.analyse(src.telemetry, turns, length)
        labels_ = an.label_phases(src.telemetry, turns, length)
        ay, axg = an.gg_points(src.telemetry)
        res["_labels"] = labels_
        res["_envelope"] = an.gg_envelope(ay, axg)
        res["_turns"] = [asdict(t) for t in turns]
        results.append(res)
    profiles = _qss_profiles(sources) if qss else {}
    for src, res in zip(sources, results, strict=True):
        if (src.car, src.track.name) in profiles:
            ref = float(profiles[src.car, src.track.name]["lap_time"][-1])
            lap = res["lap"]
            res["qss"] = {
                "standing_lap_time": ref,
                "lap_over_qss": lap["lap_time"] / ref if lap["finished"] else None,
            }
    figures: dict[str, str | list[str]] = {}
    for src in sources:
        slug = _slug(src.label)
        ref = profiles.get((src.car, src.track.name))
        figures[f"lap_{slug}"] = str(fig_lap(src, turns, out / f"lap_{slug}.png", ref))
        for p in fig_maps(src, turns, out):
            figures[p.stem] = str(p)
    figures["gg"] = str(fig_gg(sources, results, out / "gg.png"))
    figures["phases"] = str(fig_phases(sources, results, out / "phases.png"))
    figures["turns"] = [
        str(fig_turn(sources, results, i, out / "turns" / f"{t.label}.png"))
        for i, t in enumerate(turns)
        if any((r["_labels"]["apex"][i] >= 0) for r in results)
    ]
    runs_with_metrics = [s for s in sources if s.metrics]
    if runs_with_metrics:
        figures["learning_curve"] = str(
            fig_learning(runs_with_metrics, out / "learning_curve.png")
        )
    report = {
        "sources": [
            {"label": s.label, "car": s.car, "path": str(s.path), "track": s.track.name}
            for s in sources
        ],
        "turn_table": [asdict(t) for t in turns],
        "phase_thresholds": {
            "a_long_g": an.A_LONG,
            "a_lat_g": an.A_LAT,
            "approach_m": an.APPROACH,
            "exit_run_m": an.EXIT_RUN,
        },
        "runs": {
            s.label: {k: v for k, v in r.items() if not k.startswith("_")}
            for s, r in zip(sources, results, strict=True)
        },
        "phase_gain_percent": {
            f"{sources[0].label} vs {s.label}": an.phase_gain(results[0], r)
            for s, r in zip(sources[1:], results[1:], strict=True)
        },
        "learning_curve": {
            s.label: learning_curve(s.metrics) for s in runs_with_metrics
        },
        "figures": figures,
    }
    report = json_safe(report)
    (out / "analysis.json").write_text(json.dumps(report, indent=2, allow_nan=False))
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m a4wd_jax.report",
        description="GG-diagrams, lap and turn plots, track maps and the learning "
        "curve of a run directory or a telemetry .npz (and others to compare).",
    )
    p.add_argument("source", help="run directory or telemetry .npz")
    p.add_argument(
        "--compare",
        nargs="+",
        default=[],
        metavar="SRC",
        help="more sources to overlay",
    )
    p.add_argument("--out", help="output folder (default <source>/analysis)")
    p.add_argument("--track", default="brondehach", help="track of .npz sources")
    p.add_argument(
        "--labels", nargs="+", metavar="LABEL", help="legend labels, source first"
    )
    p.add_argument(
        "--qss",
        action="store_true",
        help="overlay each car's quasi-steady-state lap (a4wd_jax.qss)",
    )
    args = p.parse_args(argv)
    xla_cache.enable()
    try:
        report = write_report(
            [args.source, *args.compare], args.out, args.track, args.labels, args.qss
        )
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for label, run in report["runs"].items():
        lap = run["lap"]
        when = f"{lap['lap_time']:.2f} s" if lap["finished"] else "not finished"
        ph = ", ".join(
            f"{k} {v['mean']:.2f}" if v["mean"] is not None else f"{k} -"
            for k, v in run["phases"].items()
        )
        ref = run.get("qss")
        if ref is not None:
            when += f" (QSS {ref['standing_lap_time']:.2f} s)"
        print(
            f"{label}: {when}, envelope {run['gg_envelope']['area']:.2f} g^2; "
            f"combined g: {ph}"
        )
    for pair, gain in report["phase_gain_percent"].items():
        txt = ", ".join(
            f"{k} {v['mean']:+.1f} %" if v["mean"] is not None else f"{k} -"
            for k, v in gain.items()
        )
        print(f"gain {pair}: {txt}")
    n = sum(len(v) if isinstance(v, list) else 1 for v in report["figures"].values())
    print(f"{n} figures and analysis.json in {Path(report['figures']['gg']).parent}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
