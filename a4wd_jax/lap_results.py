"""Lap results: one owner for what an episode's telemetry says and how laps are kept.

* `episode_result`: the steps that count of one episode (a
  :func:`a4wd_jax.wrappers.run_episode` output) and its summary (finished, lap time,
  distance, steps, termination reason, wheel usage);
* `evaluation_summary`, `median_lap`, `split_evaluation`: an evaluation of several
  laps (deterministic laps from lateral offsets, then sampled ones) and what "best"
  ranks (the median deterministic lap);
* `write_lap`, `write_summary`: an evaluation folder's ``lap_<i>.npz`` (telemetry
  with the car kind's name) and ``summary.json`` (written atomically).

numpy, on top of `a4wd_jax.analysis` (the telemetry library) and `a4wd_jax.track`
(for the turns): usable from the environment layer up (the trainer's evaluations
and the evaluate CLI use it), not from physics or geometry.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from a4wd_jax import analysis
from a4wd_jax import track as trk
from a4wd_jax.files import write_json

SUMMARY = "summary.json"  # an evaluation folder's summary of its laps


def lap_file(i: int) -> str:
    """The name of lap ``i``'s telemetry file in an evaluation folder."""
    return f"lap_{i}.npz"


def track_turns(track) -> tuple:
    """(turns, length) of a track for lap analysis (brondehach's table, else
    detected from the curvature)."""
    a = trk.to_numpy(track)
    length = float(a["length"])
    return analysis.turns_for(track.name, a["curvature"], length), length


def episode_result(env, telemetry, metrics, alive, usage: bool = True) -> dict:
    """Telemetry (the steps that count, numpy) and summary of one episode of ``env``
    (:func:`a4wd_jax.wrappers.run_episode`'s output): finished, lap time, distance,
    steps, termination reason, and (``usage``) the wheel-usage figures of
    :func:`a4wd_jax.analysis.wheel_usage_row`."""
    keep = np.asarray(alive, bool)
    telemetry = {k: np.asarray(v)[keep] for k, v in telemetry.items()}
    metrics = {k: np.asarray(v)[keep] for k, v in metrics.items()}
    lap = telemetry["lap_time"][-1] if keep.any() else float("nan")
    reasons = [k for k, v in metrics.items() if k.startswith("term_") and v[-1] > 0]
    summary = {
        "finished": bool(np.isfinite(lap)),
        "lap_time": float(lap),
        "distance": float(telemetry["episode_distance"][-1]) if keep.any() else 0.0,
        "steps": int(keep.sum()),
        "reason": reasons[0] if reasons else "time_limit",
    }
    if keep.any() and usage:
        turns, length = track_turns(env.track)
        labels = analysis.label_phases(telemetry, turns, length)
        wheel_y = np.asarray(env.params.wheel_y)
        usage = analysis.wheel_usage(telemetry, labels, wheel_y)
        summary.update(analysis.wheel_usage_row(usage))
    return {"telemetry": telemetry, "summary": summary}


def median_lap(laps: list[dict]) -> float:
    """[s] the median lap time of ``laps`` (summaries), an unfinished lap counting as
    infinitely slow: finite only when more than half finished (inf for none)."""
    times = sorted(x["lap_time"] if x["finished"] else math.inf for x in laps)
    if not times:
        return math.inf
    n = len(times)
    mid = times[(n - 1) // 2 : n // 2 + 1]
    return float(sum(mid) / len(mid)) if all(map(math.isfinite, mid)) else math.inf


def evaluation_summary(laps, n_det, offsets, std, saturated, names) -> dict:
    """The summary of one evaluation: the unperturbed lap's own fields, and

    * ``laps``: every deterministic lap (offset [m], finished, lap time, distance,
      reason); ``lap_time_median`` (:func:`median_lap`: what "best" ranks),
      ``finish_rate`` and ``lap_spread`` (slowest minus fastest finished lap);
    * ``sampled_laps``, ``lap_time_sampled`` (their median), ``sampled_finish_rate``
      and ``sampled_gap`` (``lap_time_sampled / lap_time_median - 1``, NaN unless
      both are finite);
    * ``eval_std_<name>``: the policy's spread per action component, averaged over
      the unperturbed lap's steps; ``eval_saturated_<name>``: the share of the
      sampled laps' env actions with ``|a| > 0.99``.

    Args:
      laps: :func:`episode_result` summaries, the ``n_det`` deterministic laps
        first. offsets: their start offsets. std: ``[T, A]`` of the unperturbed
        lap. saturated: ``[N, A]`` booleans of the sampled laps' steps.
      names: the action's component names.
    """
    det, smp = laps[:n_det], laps[n_det:]
    keys = ("finished", "lap_time", "distance", "reason")
    summary = dict(det[0])
    summary["laps"] = [
        {"offset": float(o), **{k: lap[k] for k in keys}}
        for o, lap in zip(offsets, det, strict=True)
    ]
    summary["sampled_laps"] = [{k: lap[k] for k in keys} for lap in smp]
    finished = [lap["lap_time"] for lap in det if lap["finished"]]
    summary["lap_time_median"] = median_lap(det)
    summary["finish_rate"] = len(finished) / len(det)
    summary["lap_spread"] = max(finished) - min(finished) if finished else math.nan
    summary["lap_time_sampled"] = median_lap(smp) if smp else math.nan
    summary["sampled_finish_rate"] = (
        sum(lap["finished"] for lap in smp) / len(smp) if smp else math.nan
    )
    # Defined only where both medians are laps: a deterministic median that is no
    # lap (inf) under a finite sampled one would read -1, "infinitely faster".
    sampled, det_median = summary["lap_time_sampled"], summary["lap_time_median"]
    both = math.isfinite(sampled) and math.isfinite(det_median)
    summary["sampled_gap"] = sampled / det_median - 1.0 if both else math.nan
    std = np.asarray(std).reshape(-1, len(names))
    sat = np.asarray(saturated).reshape(-1, len(names))
    for j, name in enumerate(names):
        summary[f"eval_std_{name}"] = float(std[:, j].mean()) if len(std) else math.nan
        summary[f"eval_saturated_{name}"] = (
            float(sat[:, j].mean()) if len(sat) else math.nan
        )
    return summary


def split_evaluation(summary: dict) -> tuple[dict, dict]:
    """An :func:`evaluation_summary` as (the unperturbed lap's own fields, the
    figures over every lap: ``laps``, medians, rates, spreads, ``eval_*``)."""
    own = {"laps", "sampled_laps", "lap_spread", "finish_rate", "sampled_gap"}
    over = {k for k in summary if k in own or k.startswith(("lap_time_", "eval_"))}
    over |= {"sampled_finish_rate"} & summary.keys()
    return (
        {k: v for k, v in summary.items() if k not in over},
        {k: v for k, v in summary.items() if k in over},
    )


def write_lap(out: Path, i: int, lap: dict, car: str) -> dict:
    """Save lap ``i``'s telemetry (an `episode_result`) into the folder ``out``;
    return its summary row (with top speed and peak combined g)."""
    tel = lap["telemetry"]
    path = Path(out) / lap_file(i)
    analysis.save_telemetry(path, tel, car)
    stats = analysis.lap_summary(tel) if tel["time"].size else {}
    return {
        "lap": i,
        "file": path.name,
        **lap["summary"],
        "top_speed": stats.get("top_speed", float("nan")),
        "peak_combined_g": stats.get("peak_combined_g", float("nan")),
    }


def write_summary(out: Path, summary: dict) -> None:
    """Write an evaluation folder's ``summary.json`` (strict JSON, atomically)."""
    write_json(Path(out) / SUMMARY, summary)
