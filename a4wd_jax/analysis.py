"""Lap analysis on telemetry (SPEC §4.2, §6): g-g points, envelopes, turns and phases.

Pure numpy functions on a telemetry dict (the env's ``info["telemetry"]`` keys, one
row per agent step, per-wheel arrays ``[..., 4]`` in the order FL, FR, RL, RR), so that
they work on the output of :mod:`a4wd_jax.evaluate`, the training run's ``evals/`` and
the scripted laps alike. Main names: `combined_g` and `gg_envelope` (g-g),
`detect_corners` and :data:`BRONDEHACH_TURNS` (brondehach's turns as the paper numbers
them, frozen from the curvature by the procedure of the docs), `turn_windows`,
`label_phases` and `phase_stats` (corner phases), `wheel_usage` and `finding_metrics`
(the study's figures and findings), `analyse`, `save_telemetry` / `load_telemetry`.

Details (combined g, the GG envelope, the turns' procedure, analysis windows, corner
phases, torques): docs/analysis.md, "Definitions".
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

G = 9.81  # [m/s^2] standard gravity, for accelerations in g
A_LONG = 0.1  # [g] |a_x| threshold of braking / driving in the phase rules
A_LAT = 0.3  # [g] |a_y| above which a sample of a curvature region is mid-corner
APPROACH = 150.0  # [m] analysis window before a curvature region (braking zone)
EXIT_RUN = 60.0  # [m] analysis window after a curvature region (exit)
PHASES = ("braking", "turn_in", "mid_corner", "exit")
WHEELS = ("FL", "FR", "RL", "RR")


@dataclass(frozen=True)
class Turn:
    """One corner of a track, by arc length from the start line."""

    label: str  # e.g. "T1"; "SL" is brondehach's second-to-last corner
    name: str  # the corner's name on the circuit
    start: float  # [m] first sample of the curvature region
    apex: float  # [m] peak of the smoothed |curvature|
    end: float  # [m] last sample of the curvature region
    direction: str  # "left" | "right"
    group: str  # the paper's turn group


# Frozen from brondehach's curvature by the procedure of the module docstring.
BRONDEHACH_TURNS: tuple[Turn, ...] = (
    Turn("T1", "Paddock Hill Bend", 146.0, 280.0, 361.0, "right", "fast right-hander"),
    Turn("T2", "Druids", 551.0, 591.0, 677.0, "right", "hairpin"),
    Turn("T3", "Graham Hill Bend", 760.0, 872.0, 903.0, "left", "medium"),
    Turn("T4", "Surtees", 1152.0, 1302.0, 1325.0, "left", "medium"),
    Turn("T5", "Hawthorn Bend", 1959.0, 2058.0, 2123.0, "right", "fast sequence"),
    Turn("T6", "Westfield Bend", 2319.0, 2356.0, 2495.0, "right", "fast sequence"),
    Turn("T7", "Dingle Dell/Sheene", 2600.0, 2745.0, 2866.0, "right", "fast sequence"),
    Turn("T8", "Stirling's", 2951.0, 3018.0, 3043.0, "left", "medium"),
    Turn("SL", "Clearways", 3408.0, 3431.0, 3556.0, "right", "last corners"),
    Turn("T9", "Clark Curve", 3609.0, 3653.0, 3730.0, "right", "last corners"),
)
BRONDEHACH_LENGTH = 3919.32  # [m] the track the table was derived from

# The paper's turn groups, in driving order.
GROUPS: dict[str, tuple[str, ...]] = {
    "fast right-hander": ("T1",),
    "hairpin": ("T2",),
    "medium": ("T3", "T4", "T8"),
    "fast sequence": ("T5", "T6", "T7"),
    "last corners": ("SL", "T9"),
}


# ------------------------------------------------------------------------------------
# g-g


def gg_points(telemetry: dict) -> tuple[np.ndarray, np.ndarray]:
    """Lateral and longitudinal acceleration in g: ``(a_y / g, a_x / g)``, each [T]."""
    ax = np.asarray(telemetry["ax"], np.float64) / G
    ay = np.asarray(telemetry["ay"], np.float64) / G
    return ay, ax


def combined_g(telemetry: dict) -> np.ndarray:
    """[T] combined acceleration ``sqrt(a_x^2 + a_y^2) / g``."""
    ay, ax = gg_points(telemetry)
    return np.hypot(ax, ay)


def gg_envelope(ay_g: np.ndarray, ax_g: np.ndarray, bins: int = 36) -> dict:
    """Maximum combined g per direction bin, and the enclosed area.

    Args:
      ay_g: [T] lateral acceleration [g] (horizontal axis of the GG-diagram).
      ax_g: [T] longitudinal acceleration [g] (vertical axis).
      bins: number of equal direction bins over 360 deg.

    Returns:
      ``angle`` [bins] bin centres [rad] (``atan2(a_x, a_y)``; one bin is centred
      on each axis direction when ``bins % 4 == 0``: left 0, drive pi/2), ``radius``
      [bins] maximum combined g per bin (0 where a bin is empty), ``x``/``y`` [bins] the
      envelope's points (``a_y``, ``a_x`` [g]), ``area`` [g^2] of that polygon,
      ``count`` [bins] samples per bin.
    """
    ay_g = np.asarray(ay_g, np.float64).ravel()
    ax_g = np.asarray(ax_g, np.float64).ravel()
    width = 2.0 * np.pi / bins
    centre = -np.pi + width * np.arange(bins)
    theta = np.arctan2(ax_g, ay_g)
    idx = np.mod(np.rint((theta + np.pi) / width).astype(int), bins)
    r = np.hypot(ax_g, ay_g)
    radius = np.zeros(bins)
    np.maximum.at(radius, idx, r)
    count = np.bincount(idx, minlength=bins)
    x, y = radius * np.cos(centre), radius * np.sin(centre)
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    return {
        "angle": centre,
        "radius": radius,
        "x": x,
        "y": y,
        "area": area,
        "count": count,
    }


# ------------------------------------------------------------------------------------
# Corners


def smooth_periodic(values: np.ndarray, width: int) -> np.ndarray:
    """Moving average of ``width`` samples over a closed loop."""
    values = np.asarray(values, np.float64)
    w = max(int(width), 1)
    if w == 1:
        return values.copy()
    padded = np.concatenate([values[-w:], values, values[:w]])
    return np.convolve(padded, np.ones(w) / w, mode="same")[w:-w]


def detect_corners(
    curvature: np.ndarray,
    length: float,
    threshold: float = 1.0 / 250.0,
    smooth: float = 30.0,
    min_turn: float = 0.35,
    merge_gap: float = 40.0,
) -> list[Turn]:
    """Corners of a closed track from its curvature, in driving order.

    The same rule as :func:`a4wd_jax.plots.detect_turns`: smoothed ``|k|`` above
    ``threshold``, same-direction regions less than ``merge_gap`` apart merged, at
    least ``min_turn`` of net heading change.

    Args:
      curvature: [N] centre-line curvature [1/m] at uniform arc-length samples, + left.
      length: [m] track length.
      threshold: [1/m] smoothed |curvature| above which the road turns.
      smooth: [m] moving-average width.
      min_turn: [rad] smallest heading change of a corner.
      merge_gap: [m] gap below which two same-direction regions are one corner.

    Returns:
      Turns labelled ``C1``, ``C2``, ... with group ``"detected"``.
    """
    k = np.asarray(curvature, np.float64)
    n = k.size
    ds = float(length) / n
    ks = smooth_periodic(k, int(round(smooth / ds)))
    on = np.abs(ks) > threshold
    if on.all() or not on.any():
        return []
    shift = int(np.argmin(on))  # index 0 on a straight: no region wraps
    on_r, sg_r, ks_r = (np.roll(a, -shift) for a in (on, np.sign(ks), ks))
    regions: list[list] = []
    i = 0
    while i < n:
        if on_r[i]:
            j = i
            while j + 1 < n and on_r[j + 1] and sg_r[j + 1] == sg_r[i]:
                j += 1
            if (
                regions
                and regions[-1][2] == sg_r[i]
                and i - regions[-1][1] <= round(merge_gap / ds)
            ):
                regions[-1][1] = j
            else:
                regions.append([i, j, sg_r[i]])
            i = j + 1
        else:
            i += 1
    out = []
    for i, j, sign in regions:
        if abs(ks_r[i : j + 1].sum() * ds) < min_turn:
            continue
        apex = i + int(np.argmax(np.abs(ks_r[i : j + 1])))
        s0, sa, s1 = (((q + shift) % n) * ds for q in (i, apex, j))
        out.append((s0, sa, s1, "left" if sign > 0 else "right"))
    out.sort()
    return [
        Turn(f"C{m}", f"corner {m}", s0, sa, s1, d, "detected")
        for m, (s0, sa, s1, d) in enumerate(out, start=1)
    ]


def turns_for(track_name: str, curvature=None, length: float | None = None):
    """The paper's table for brondehach, else the corners detected from curvature."""
    if track_name == "brondehach":
        return BRONDEHACH_TURNS
    if curvature is None or length is None:
        raise ValueError(f"track {track_name!r}: pass its curvature and length")
    return tuple(detect_corners(curvature, length))


def turn_windows(turns, length: float) -> list[tuple[float, float]]:
    """[m] ``(from, to)`` analysis window of each turn (approach and exit added)."""
    out = []
    n = len(turns)
    for i, t in enumerate(turns):
        prev_end = turns[i - 1].end if i > 0 else turns[-1].end - length
        next_start = turns[i + 1].start if i + 1 < n else turns[0].start + length
        lo = max(t.start - APPROACH, prev_end) if n > 1 else t.start - APPROACH
        hi = min(t.end + EXIT_RUN, next_start) if n > 1 else t.end + EXIT_RUN
        out.append((lo, hi))
    return out


def _in_range(s: np.ndarray, lo: float, hi: float, length: float) -> np.ndarray:
    """Samples with arc length in [lo, hi] on a loop of ``length`` (lo may be < 0)."""
    rel = np.mod(s - lo, length)
    return rel <= (hi - lo)


def _position(telemetry: dict, length: float) -> np.ndarray:
    return np.mod(np.asarray(telemetry["s"], np.float64), length)


def label_phases(telemetry: dict, turns, length: float) -> dict:
    """Turn and phase of every sample.

    Args:
      telemetry: dict with ``s``, ``ax``, ``ay``, ``speed`` ([T]).
      turns: the track's turns (e.g. :data:`BRONDEHACH_TURNS`).
      length: [m] track length.

    Returns:
      ``turn`` [T] int index into ``turns`` (-1 outside every window; where two
      windows overlap, the later turn's), ``phase`` [T] int index into
      :data:`PHASES` (-1: none), ``phase_turn`` [T] int index of the turn whose rule
      set the sample's phase (-1 with the phase; differs from ``turn`` on an exit
      that overlaps the next turn's approach), ``apex`` [len(turns)] int sample index
      of each turn's driven apex (-1 if the lap never reached the turn).
    """
    s = _position(telemetry, length)
    ay, ax = gg_points(telemetry)
    speed = np.asarray(telemetry["speed"], np.float64)
    t_n = s.size
    turn_of = np.full(t_n, -1)
    phase = np.full(t_n, -1)
    phase_turn = np.full(t_n, -1)
    apexes = np.full(len(turns), -1)
    for i, (t, (lo, hi)) in enumerate(
        zip(turns, turn_windows(turns, length), strict=True)
    ):
        win = np.flatnonzero(_in_range(s, lo, hi, length))
        core = np.flatnonzero(_in_range(s, t.start, t.end, length))
        if core.size == 0:
            continue
        apex = int(core[np.argmin(speed[core])])
        apexes[i] = apex
        turn_of[win] = i
        before = win[win < apex]
        after = win[win > apex]
        braking = ax < -A_LONG
        lateral = np.abs(ay) > np.abs(ax)
        for k, idx in (
            (0, before[braking[before] & ~lateral[before]]),
            (1, before[braking[before] & lateral[before]]),
            (2, core[(np.abs(ax[core]) <= A_LONG) & (np.abs(ay[core]) >= A_LAT)]),
            (3, after[ax[after] > A_LONG]),
        ):
            phase[idx] = k
            phase_turn[idx] = i
    return {"turn": turn_of, "phase": phase, "phase_turn": phase_turn, "apex": apexes}


def _stats(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"mean": float("nan"), "p90": float("nan"), "n": 0}
    return {
        "mean": float(np.mean(values)),
        "p90": float(np.percentile(values, 90)),
        "n": int(values.size),
    }


def phase_stats(telemetry: dict, labels: dict) -> dict:
    """Combined g [g] per phase over all turns: ``{phase: {mean, p90, n}}``."""
    c = combined_g(telemetry)
    return {p: _stats(c[labels["phase"] == k]) for k, p in enumerate(PHASES)}


def net_torque(telemetry: dict) -> np.ndarray:
    """[T, 4] wheel torque ``drive - brake`` [N m] (FL, FR, RL, RR)."""
    return np.asarray(telemetry["drive_torque"], np.float64) - np.asarray(
        telemetry["brake_torque"], np.float64
    )


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if x.size else float("nan")


def turn_stats(telemetry: dict, turns, labels: dict) -> list[dict]:
    """Per-turn numbers: speeds, time, steering, combined g per phase, torques.

    Torques [N m], means over the window's samples: ``inside``/``outside`` (the
    turn's inside and outside wheels, front and rear together) and ``front``/``rear``
    of the net torque when driving (net > 0) and of the brake torque when braking
    (phase braking or turn-in); steering [deg] of the road wheels.
    """
    speed = np.asarray(telemetry["speed"], np.float64)
    steer = np.degrees(np.asarray(telemetry["steer"], np.float64))
    time = np.asarray(telemetry["time"], np.float64)
    c = combined_g(telemetry)
    net = net_torque(telemetry)
    brake = np.asarray(telemetry["brake_torque"], np.float64)
    out = []
    for i, t in enumerate(turns):
        row = {**asdict(t), "reached": bool(labels["apex"][i] >= 0)}
        win = np.flatnonzero(labels["turn"] == i)
        if win.size == 0 or labels["apex"][i] < 0:
            out.append(row)
            continue
        ph = labels["phase"][win]
        inside = [1, 3] if t.direction == "right" else [0, 2]
        outside = [0, 2] if t.direction == "right" else [1, 3]
        drive = net[win].clip(min=0.0)
        brk = brake[win][(ph == 0) | (ph == 1)]
        mid = win[ph == 2]
        row.update(
            entry_speed=float(speed[win[0]]),
            min_speed=float(speed[labels["apex"][i]]),
            exit_speed=float(speed[win[-1]]),
            time=float(time[win[-1]] - time[win[0]]),
            max_abs_steer=float(np.abs(steer[win]).max()),
            mid_abs_steer=_mean(np.abs(steer[mid])),
            peak_combined_g=float(c[win].max()),
            phases={p: _stats(c[win][ph == k]) for k, p in enumerate(PHASES)},
            drive_torque={
                "inside": _mean(drive[:, inside]),
                "outside": _mean(drive[:, outside]),
                "front": _mean(drive[:, :2]),
                "rear": _mean(drive[:, 2:]),
            },
            brake_torque={
                "inside": _mean(brk[:, inside]),
                "outside": _mean(brk[:, outside]),
                "front": _mean(brk[:, :2]),
                "rear": _mean(brk[:, 2:]),
            },
        )
        out.append(row)
    return out


def group_stats(telemetry: dict, turns, labels: dict, groups=None) -> dict:
    """Combined g per phase and torque splits pooled over each of the paper's groups."""
    groups = GROUPS if groups is None else groups
    label_index = {t.label: i for i, t in enumerate(turns)}
    c = combined_g(telemetry)
    net = net_torque(telemetry)
    brake = np.asarray(telemetry["brake_torque"], np.float64)
    out = {}
    for name, labels_ in groups.items():
        idx = [label_index[x] for x in labels_ if x in label_index]
        if not idx:
            continue
        sel = np.isin(labels["turn"], idx)
        ph = labels["phase"]
        brk = brake[sel & ((ph == 0) | (ph == 1))]
        out[name] = {
            "turns": list(labels_),
            "phases": {p: _stats(c[sel & (ph == k)]) for k, p in enumerate(PHASES)},
            "brake_front": _mean(brk[:, :2]),
            "brake_rear": _mean(brk[:, 2:]),
            "drive_front": _mean(net[sel].clip(min=0.0)[:, :2]),
            "drive_rear": _mean(net[sel].clip(min=0.0)[:, 2:]),
        }
    return out


# ------------------------------------------------------------------------------------
# How the wheels are used: four-wheel braking, fighting wheels, direct yaw moment

HARD_BRAKING = 1.0  # [g] a_x below -this is a hard-braking step
TORQUE_ON = 10.0  # [N m] a wheel drives / brakes when its torque exceeds this
WHEEL_Y = (0.84, -0.84, 0.80, -0.80)  # [m] car7-trb1's wheel y (cars.CAR7), FL..RR
WHEEL_USAGE_KEYS = (
    "four_wheel_braking",
    "decel_p95",
    "drive_and_brake",
    "yaw_corr",
    "yaw_corr_front",
    "yaw_corr_rear",
) + tuple(f"yaw_moment_{p}" for p in PHASES)


def yaw_moment(telemetry: dict, wheel_y=WHEEL_Y) -> dict:
    """Direct yaw moment of the wheels' longitudinal forces [N m], counter-clockwise +.

    ``M_z = sum_i -y_i F_x,i`` with ``F_x`` in each wheel's frame (the usual direct
    yaw-control definition; the steered fronts' small lateral lever is left out), i.e.
    per axle ``(F_x,right - F_x,left) w / 2``: positive when the right wheels push
    harder, which turns the car left. Torque vectoring into a turn gives ``M_z`` with
    the sign of the lateral acceleration (``a_y > 0`` in a left turn).

    Returns:
      ``front``, ``rear``, ``total``: [T] each.
    """
    fx = np.asarray(telemetry["fx"], np.float64)
    m = -fx * np.asarray(wheel_y, np.float64)
    front, rear = m[:, :2].sum(axis=1), m[:, 2:].sum(axis=1)
    return {"front": front, "rear": rear, "total": front + rear}


def _corr(x: np.ndarray, y: np.ndarray) -> float:
    if x.size < 3 or np.std(x) == 0.0 or np.std(y) == 0.0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def wheel_usage(telemetry: dict, labels: dict, wheel_y=WHEEL_Y) -> dict:
    """The study's torque questions, answered by one lap (JSON-ready scalars).

    * ``four_wheel_braking``: share of the hard-braking steps (``a_x < -1 g``) in
      which all four wheels brake (brake torque > 10 N m); NaN without such steps;
    * ``decel_p95``: [g] 95th percentile of the deceleration ``-a_x`` over the
      braking-zone samples (phases braking and turn-in of every turn);
    * ``drive_and_brake``: share of all steps in which some wheel drives (drive
      torque > 10 N m) while another brakes;
    * ``yaw_moment``: :func:`yaw_moment` against the lateral acceleration over the
      corner samples (any phase): per axle and in total its correlation with
      ``a_y``, and per phase the mean moment [N m], the mean ``a_y`` [g] and the
      correlation.
    """
    ax = np.asarray(telemetry["ax"], np.float64) / G
    ay = np.asarray(telemetry["ay"], np.float64) / G
    brake = np.asarray(telemetry["brake_torque"], np.float64) > TORQUE_ON
    drive = np.asarray(telemetry["drive_torque"], np.float64) > TORQUE_ON
    hard = ax < -HARD_BRAKING
    phase = labels["phase"]
    zone = (phase == 0) | (phase == 1)
    corner = phase >= 0
    mz = yaw_moment(telemetry, wheel_y)
    per_phase = {}
    for k, p in enumerate(PHASES):
        sel = phase == k
        per_phase[p] = {
            "n": int(sel.sum()),
            "moment_mean": _mean(mz["total"][sel]),
            "ay_mean": _mean(ay[sel]),
            "corr": _corr(mz["total"][sel], ay[sel]),
        }
    return {
        "hard_braking_steps": int(hard.sum()),
        "four_wheel_braking": _mean(brake[hard].all(axis=1).astype(float)),
        "decel_p95": float(np.percentile(-ax[zone], 95)) if zone.any() else np.nan,
        "drive_and_brake": _mean((drive.any(axis=1) & brake.any(axis=1)).astype(float)),
        "yaw_moment": {
            "corr_total": _corr(mz["total"][corner], ay[corner]),
            "corr_front": _corr(mz["front"][corner], ay[corner]),
            "corr_rear": _corr(mz["rear"][corner], ay[corner]),
            "phases": per_phase,
        },
    }


def wheel_usage_row(usage: dict) -> dict:
    """:func:`wheel_usage` flattened to the scalars logged per evaluation lap
    (keys :data:`WHEEL_USAGE_KEYS`)."""
    y = usage["yaw_moment"]
    row = {
        "four_wheel_braking": usage["four_wheel_braking"],
        "decel_p95": usage["decel_p95"],
        "drive_and_brake": usage["drive_and_brake"],
        "yaw_corr": y["corr_total"],
        "yaw_corr_front": y["corr_front"],
        "yaw_corr_rear": y["corr_rear"],
    }
    for p, v in y["phases"].items():
        row[f"yaw_moment_{p}"] = v["moment_mean"]
    return row


# ------------------------------------------------------------------------------------
# The study's findings, measured on one lap

FINDING_KEYS = (
    "braking_g",
    "turn_in_g",
    "entry_g",
    "mid_corner_steer_deg",
    "mid_corner_net_inside",
    "mid_corner_net_outside",
    "inside_rear_braking",
    "corner_drive_inside",
    "corner_drive_outside",
    "medium_brake_rear_share",
)


def side_wheels(labels: dict, turns) -> dict:
    """Each sample's inside and outside wheels by the direction of the turn whose
    rule set its phase (``labels["phase_turn"]``; so the exit of a right-hander that
    overlaps the approach of a left-hander stays a right-hander's). A short kink of
    the other direction inside a merged turn counts as the turn's direction.

    Returns:
      ``inside_front``, ``inside_rear``, ``outside_front``, ``outside_rear``: [T] int
      wheel indices (FL 0, FR 1, RL 2, RR 3); samples without a phase get the
      left-turn assignment and are masked by the callers (``labels["phase"] >= 0``).
    """
    turn = np.asarray(labels["phase_turn"])
    right = np.array([t.direction == "right" for t in turns] + [False])
    inside_front = right[turn].astype(int)  # turn -1 reads the trailing False
    return {
        "inside_front": inside_front,
        "inside_rear": inside_front + 2,
        "outside_front": 1 - inside_front,
        "outside_rear": 3 - inside_front,
    }


def _pair_mean(values: np.ndarray, a: np.ndarray, b: np.ndarray, sel: np.ndarray):
    """Mean over samples ``sel`` of the mean of wheels ``a`` and ``b`` [per wheel]."""
    rows = np.arange(values.shape[0])
    pair = 0.5 * (values[rows, a] + values[rows, b])
    return _mean(pair[sel])


def torque_vectoring(telemetry: dict, labels: dict, turns, wheel_y=WHEEL_Y) -> dict:
    """Per corner phase, how the wheels' torques and forces turn the car.

    ``moment_into`` [N m]: the mean direct yaw moment (:func:`yaw_moment`) signed by
    the turn's direction (+ for a left-hander, - for a right-hander), so it is
    positive where the moment turns the car into the corner in either direction
    (``moment_into_front`` / ``_rear`` per axle); ``corr``: its correlation with
    ``a_y`` (unsigned, as :func:`wheel_usage`); ``net_inside`` / ``net_outside``
    [N m per wheel]: mean net torque (drive - brake) of the inside / outside wheels
    and ``outside_minus_inside``, their difference (> 0: the outside wheels push
    harder or brake less, a moment into the turn); ``n``: samples.

    Returns:
      ``{phase: {...}}`` over :data:`PHASES`.
    """
    phase = np.asarray(labels["phase"])
    side = side_wheels(labels, turns)
    sign = 1.0 - 2.0 * side["inside_front"]  # +1 left-hander, -1 right-hander
    mz = yaw_moment(telemetry, wheel_y)
    ay = np.asarray(telemetry["ay"], np.float64)
    net = net_torque(telemetry)
    out = {}
    for k, p in enumerate(PHASES):
        sel = phase == k
        inside = _pair_mean(net, side["inside_front"], side["inside_rear"], sel)
        outside = _pair_mean(net, side["outside_front"], side["outside_rear"], sel)
        out[p] = {
            "n": int(sel.sum()),
            "moment_into": _mean((sign * mz["total"])[sel]),
            "moment_into_front": _mean((sign * mz["front"])[sel]),
            "moment_into_rear": _mean((sign * mz["rear"])[sel]),
            "corr": _corr(mz["total"][sel], ay[sel]),
            "net_inside": inside,
            "net_outside": outside,
            "outside_minus_inside": outside - inside,
        }
    return out


def finding_metrics(telemetry: dict, turns, length: float, labels=None) -> dict:
    """The numbers behind the study's findings (2)-(4), from one lap.

    * (2) combined g [g] in the braking zones: ``braking_g`` and ``turn_in_g`` (the
      phases' means), ``entry_g`` (both phases' samples pooled);
    * (3) ``mid_corner_steer_deg``: mean road-wheel ``|steer|`` [deg] over the
      mid-corner samples; ``mid_corner_net_inside`` / ``_outside``: mean net torque
      (drive - brake) [N m per wheel] of the inside / outside wheels there;
      ``inside_rear_braking``: share of the turn-in and mid-corner samples in which
      the inside rear wheel brakes harder than the outside rear by more than
      :data:`TORQUE_ON` (differential braking: an even brake on all four wheels,
      the passive car's pedal, never counts);
    * (4) ``corner_drive_inside`` / ``_outside``: mean driving torque (the net torque
      where positive, else 0) [N m per wheel] of the inside / outside wheels over all
      corner-phase samples; ``medium_brake_rear_share``: the rear wheels' share of
      the brake torque in the braking zones (braking and turn-in) of the medium
      corners (group ``medium``).

    NaN where a lap has no sample of the kind.
    """
    labels = label_phases(telemetry, turns, length) if labels is None else labels
    phase = np.asarray(labels["phase"])
    c = combined_g(telemetry)
    steer = np.degrees(np.abs(np.asarray(telemetry["steer"], np.float64)))
    net = net_torque(telemetry)
    brake = np.asarray(telemetry["brake_torque"], np.float64)
    side = side_wheels(labels, turns)
    inside = (side["inside_front"], side["inside_rear"])
    outside = (side["outside_front"], side["outside_rear"])
    mid, entry, corner = phase == 2, (phase == 0) | (phase == 1), phase >= 0
    drive = net.clip(min=0.0)
    rows = np.arange(phase.size)
    inside_rear_brakes = (
        brake[rows, side["inside_rear"]] - brake[rows, side["outside_rear"]] > TORQUE_ON
    )
    medium = [i for i, t in enumerate(turns) if t.group == "medium"]
    zone = entry & np.isin(labels["turn"], medium)
    brake_sum = brake[zone].sum(axis=0)
    return {
        "braking_g": _mean(c[phase == 0]),
        "turn_in_g": _mean(c[phase == 1]),
        "entry_g": _mean(c[entry]),
        "mid_corner_steer_deg": _mean(steer[mid]),
        "mid_corner_net_inside": _pair_mean(net, *inside, mid),
        "mid_corner_net_outside": _pair_mean(net, *outside, mid),
        "inside_rear_braking": _mean(
            inside_rear_brakes[(phase == 1) | mid].astype(float)
        ),
        "corner_drive_inside": _pair_mean(drive, *inside, corner),
        "corner_drive_outside": _pair_mean(drive, *outside, corner),
        "medium_brake_rear_share": float(brake_sum[2:].sum() / brake_sum.sum())
        if brake_sum.sum() > 0.0
        else float("nan"),
    }


def lap_summary(telemetry: dict) -> dict:
    """Lap time [s] (NaN if not finished), distance [m], top speed, peak combined g."""
    lap = np.asarray(telemetry["lap_time"], np.float64)
    finished = bool(lap.size and np.isfinite(lap[-1]))
    return {
        "finished": finished,
        "lap_time": float(lap[-1]) if finished else float("nan"),
        "distance": float(np.asarray(telemetry["episode_distance"])[-1]),
        "time": float(np.asarray(telemetry["time"])[-1]),
        "top_speed": float(np.max(telemetry["speed"])),
        "peak_combined_g": float(np.max(combined_g(telemetry))),
        "steps": int(lap.size),
    }


def analyse(telemetry: dict, turns, length: float, bins: int = 36) -> dict:
    """Everything of one lap: summary, envelope, phases, turns, groups (JSON-ready)."""
    labels = label_phases(telemetry, turns, length)
    ay, ax = gg_points(telemetry)
    env = gg_envelope(ay, ax, bins)
    return {
        "lap": lap_summary(telemetry),
        "gg_envelope": {
            "area": env["area"],
            "max_braking": float(max(-ax.min(), 0.0)),
            "max_drive": float(max(ax.max(), 0.0)),
            "max_lateral": float(np.abs(ay).max()),
            "angle_deg": np.degrees(env["angle"]).round(2).tolist(),
            "radius": env["radius"].round(4).tolist(),
        },
        "phases": phase_stats(telemetry, labels),
        "turns": turn_stats(telemetry, turns, labels),
        "groups": group_stats(telemetry, turns, labels),
        "wheels": wheel_usage(telemetry, labels),
        "torque_vectoring": torque_vectoring(telemetry, labels, turns),
        "findings": finding_metrics(telemetry, turns, length, labels),
    }


def phase_gain(a: dict, b: dict) -> dict:
    """Percent gain of run ``a`` over run ``b`` in combined g per phase (mean, p90)."""
    out = {}
    for p in PHASES:
        pa, pb = a["phases"][p], b["phases"][p]
        out[p] = {
            k: 100.0 * (pa[k] / pb[k] - 1.0) if pb[k] and np.isfinite(pb[k]) else None
            for k in ("mean", "p90")
        }
    return out


def seed_band(curves) -> dict:
    """Median and range over seeds of one quantity against env steps.

    Args:
      curves: one ``(steps, values)`` pair of 1-d arrays per seed (e.g. each run's
        deterministic evaluation laps); ``values`` may hold ``inf`` (a lap that did
        not finish counts as infinitely slow) or NaN (no value: left out).

    Returns:
      ``steps``: the sorted union of the seeds' steps; at each, over the seeds that
      have a value there: ``median`` (``inf`` when at least half are ``inf``),
      ``low`` / ``high`` the smallest / largest finite value (NaN if none), ``n`` the
      number of seeds.
    """
    tables = [
        dict(
            zip(
                np.asarray(st, float).tolist(),
                np.asarray(v, float).tolist(),
                strict=True,
            )
        )
        for st, v in curves
    ]
    steps = np.array(sorted(set().union(*tables))) if tables else np.zeros(0)
    med, low, high, n = [], [], [], []
    for step in steps.tolist():
        vals = np.array(
            [t[step] for t in tables if step in t and not np.isnan(t[step])]
        )
        fin = vals[np.isfinite(vals)]
        n.append(vals.size)
        med.append(float(np.median(vals)) if vals.size else np.nan)
        low.append(float(fin.min()) if fin.size else np.nan)
        high.append(float(fin.max()) if fin.size else np.nan)
    return {
        "steps": steps,
        "median": np.asarray(med),
        "low": np.asarray(low),
        "high": np.asarray(high),
        "n": np.asarray(n, int),
    }


# Telemetry files.

CAR_KEY = "car"  # the car kind's name in a telemetry .npz (a 0-d string array)


def save_telemetry(path, telemetry: dict, car: str) -> None:
    """Write a lap's telemetry as a compressed ``.npz`` with the car kind's name.

    Args:
      path: the file (``.npz``).
      telemetry: channel name -> array (SPEC §4.2).
      car: the car kind, ``"active"``, ``"passive"`` or ``"fixed_split"``, stored
        under :data:`CAR_KEY` (a string array: no pickle needed to read it).
    """
    if CAR_KEY in telemetry:
        raise ValueError(f"the telemetry already has a channel {CAR_KEY!r}")
    np.savez_compressed(path, **telemetry, **{CAR_KEY: np.asarray(str(car))})


def load_telemetry(path, fallback: str | None = None) -> tuple[dict, str]:
    """(telemetry, car kind) of a telemetry ``.npz`` written by :func:`save_telemetry`.

    Files written before the car's name was recorded have none; their car is then
    ``fallback`` if given (e.g. the run's config), else guessed as it was then:
    ``"passive"`` when there is a ``gear`` channel, else ``"active"`` (such files
    predate the fixed-split car, whose telemetry is the active car's).
    """
    with np.load(path) as data:
        telemetry = {k: np.asarray(data[k]) for k in data.files}
    car = telemetry.pop(CAR_KEY, None)
    if car is not None:
        return telemetry, str(car.item())
    if fallback is not None:
        return telemetry, fallback
    return telemetry, ("passive" if "gear" in telemetry else "active")
