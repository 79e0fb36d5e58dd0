"""TORCS as the reference simulator: ``torcs -r`` races timed with start-up removed.

TORCS (``apt-get install torcs``; never a dependency) races its robot ``bt`` (driver
8, which drives car7-trb1) alone on brondehach without graphics. A race's wall time
includes TORCS's start-up (loading the track, the car and the robot: seconds on this
machine), which says nothing about how fast it simulates. So every rate here is the
difference of two races of different lengths: (simulated time of the long race - of
the short one) / (wall time of the long race - of the short one), in physics steps of
0.002 s (500 Hz) per second; an agent step is 25 of them (0.05 s), as ours. For one
process per core, the same with two races of each length at once, one pinned to each
core (``taskset``): the sum of their simulated times over one shared wall clock (from
the first start to the last end).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

PHYSICS_DT = 0.002  # [s] TORCS's simulation step (500 Hz)

TORCS_RACE = """<?xml version="1.0" encoding="UTF-8"?>
<!DOCTYPE params SYSTEM "params.dtd">
<params name="Quick Race" type="param" mode="mw">
  <section name="Header"><attstr name="name" val="Quick Race"/></section>
  <section name="Tracks"><attnum name="maximum number" val="1"/>
    <section name="1"><attstr name="name" val="brondehach"/>
      <attstr name="category" val="road"/></section></section>
  <section name="Races"><section name="1">
    <attstr name="name" val="Quick Race"/></section></section>
  <section name="Quick Race">
    <attnum name="distance" val="0"/><attstr name="type" val="race"/>
    <attstr name="starting order" val="drivers list"/>
    <attstr name="restart" val="yes"/><attnum name="laps" val="{laps}"/>
    <attstr name="display mode" val="results only"/></section>
  <section name="Drivers"><attnum name="maximum number" val="40"/>
    <attnum name="focused idx" val="0"/>
    <section name="1"><attnum name="idx" val="8"/>
      <attstr name="module" val="bt"/></section></section>
</params>
"""


def binary() -> str | None:
    """The installed ``torcs``, or None."""
    for name in ("torcs", "/usr/games/torcs"):
        path = shutil.which(name)
        if path:
            return path
    return None


def race(
    exe: str, laps: int, folder: Path, core: int | None = None
) -> tuple[float, float]:
    """(wall seconds, simulated seconds) of one ``torcs -r`` race of ``laps`` laps."""
    path = folder / f"race{laps}.xml"
    path.write_text(TORCS_RACE.format(laps=laps))
    cmd = [exe, "-r", str(path)]
    if core is not None:
        cmd = ["taskset", "-c", str(core), *cmd]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    sim = [float(m) for m in re.findall(r"Sim Time:\s+([\d.]+)", out.stdout)]
    if not sim:
        raise RuntimeError(f"torcs -r printed no simulated time: {out.stdout[-500:]}")
    return wall, sim[-1]


def concurrent(exe: str, laps: int, folder: Path, cores: int) -> tuple[float, float]:
    """(shared wall seconds, summed simulated seconds) of ``cores`` races at once,
    race i pinned to core i."""
    t0 = time.perf_counter()
    with ThreadPoolExecutor(cores) as pool:
        runs = list(pool.map(lambda c: race(exe, laps, folder, c), range(cores)))
    return time.perf_counter() - t0, sum(sim for _, sim in runs)


def startup_free_rate(short: tuple[float, float], long: tuple[float, float]) -> float:
    """Physics steps/s from two (wall s, simulated s) races of different lengths: the
    start-up, the same in both, cancels in the differences."""
    (w1, s1), (w2, s2) = short, long
    if not (w2 > w1 and s2 > s1):
        raise ValueError(
            f"the long race {long} is not longer than the short one {short}"
        )
    return (s2 - s1) / PHYSICS_DT / (w2 - w1)


def rates(short_laps: int = 1, long_laps: int = 10, cores: int = 2) -> dict:
    """One repeat: TORCS's physics steps/s as one process and as ``cores``
    processes at once, start-up removed, with the races' raw times."""
    exe = binary()
    if exe is None:
        raise RuntimeError("torcs is not installed (apt-get install torcs)")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        race(exe, short_laps, folder)  # the first run creates ~/.torcs
        one_short = race(exe, short_laps, folder, 0)
        one_long = race(exe, long_laps, folder, 0)
        all_short = concurrent(exe, short_laps, folder, cores)
        all_long = concurrent(exe, long_laps, folder, cores)
    return {
        "physics_steps_per_s_one_process": startup_free_rate(one_short, one_long),
        "physics_steps_per_s_per_machine": startup_free_rate(all_short, all_long),
        "races": {
            "one_process": [one_short, one_long],
            "per_machine": [all_short, all_long],
        },
        "laps": [short_laps, long_laps],
        "processes": cores,
    }
