"""Agent steps per second of the racing env (25 physics steps + lidar + reward each).

``python experiments/bench/env.py [--envs 1 64 512 2048 8192] [--steps 20]``: for each
batch size, a jitted ``lax.scan`` of ``--steps`` agent steps of the auto-resetting
batched env (``a4wd_jax.wrappers.wrap``) with random actions, best of ``--repeats``
after a warm-up compile; also the physics alone and the lidar alone at 2048 envs, so
the table shows where the time goes.

TORCS (``apt-get install torcs``; not a dependency) is timed where it is installed:
``torcs -r`` races the robot ``bt`` (driver 8, which drives car7-trb1) alone on
brondehach for 1 and for ``--torcs-laps`` laps without graphics, and the difference
of the wall times over the difference of the simulated times gives TORCS's physics
steps/s (500 Hz) without its start-up; then two such races run at once, one per core.
An "agent step" of TORCS is counted as 25 of its physics steps (0.05 s), as ours.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import jax
from dynamics import cpu_name  # experiments/bench/dynamics.py

from a4wd_jax import lidar, make_env, wrappers


def best_of(fn, *args, repeats: int, calls: int = 1) -> float:
    """Seconds per call: the best of ``repeats`` timings of ``calls`` calls in a row
    (after a compiling warm-up). Calls of a few ms need several per timing: one
    call's time on this shared machine varies by 2 x."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            out = fn(*args)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


def env_rate(car: str, n_envs: int, steps: int, repeats: int) -> float:
    env = wrappers.wrap(make_env(car, start="random"), n_envs)

    @jax.jit
    def run(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (n_envs, env.action_size), minval=-1, maxval=1)
            return env.step(s, a), None

        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    return n_envs * steps / best_of(run, state, jax.random.PRNGKey(1), repeats=repeats)


def lidar_rate(n_envs: int, repeats: int) -> float:
    env = make_env("active", start="random")
    states = jax.jit(jax.vmap(env.reset))(
        jax.random.split(jax.random.PRNGKey(0), n_envs)
    )
    car, s = states.pipeline_state.car, states.pipeline_state.s
    scan = jax.jit(jax.vmap(lidar.scan, in_axes=(None, 0, 0, 0, 0)))
    dt = best_of(scan, env.track, car.x, car.y, car.yaw, s, repeats=repeats)
    return n_envs / dt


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


def _torcs_binary() -> str | None:
    for name in ("torcs", "/usr/games/torcs"):
        path = shutil.which(name)
        if path:
            return path
    return None


def torcs_race(binary: str, laps: int, folder: Path) -> tuple[float, float]:
    """(wall seconds, simulated seconds) of a ``torcs -r`` race of ``laps`` laps."""
    race = folder / f"race{laps}.xml"
    race.write_text(TORCS_RACE.format(laps=laps))
    t0 = time.perf_counter()
    out = subprocess.run(
        [binary, "-r", str(race)], capture_output=True, text=True, timeout=600
    )
    wall = time.perf_counter() - t0
    sim = [float(m) for m in re.findall(r"Sim Time:\s+([\d.]+)", out.stdout)]
    if not sim:
        raise RuntimeError(f"torcs -r printed no simulated time: {out.stdout[-500:]}")
    return wall, sim[-1]


def torcs_rates(laps: int) -> tuple[float, float]:
    """TORCS physics steps/s of one process, and of two processes at once."""
    binary = _torcs_binary()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        torcs_race(binary, 1, folder)  # first run creates ~/.torcs
        w1, s1 = torcs_race(binary, 1, folder)
        wn, sn = torcs_race(binary, laps, folder)
        one = (sn - s1) / 0.002 / (wn - w1)
        from concurrent.futures import ThreadPoolExecutor

        t0 = time.perf_counter()
        with ThreadPoolExecutor(2) as pool:
            runs = list(pool.map(lambda _: torcs_race(binary, laps, folder), range(2)))
        wall = time.perf_counter() - t0
        two = sum(s for _, s in runs) / 0.002 / wall
    return one, two


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64, 512, 2048, 8192])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--car", default="active", choices=["active", "passive"])
    parser.add_argument("--torcs-laps", type=int, default=20)
    args = parser.parse_args()
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} CPUs, jax {jax.__version__} on "
        f"{jax.devices()[0].platform}; {args.car} car, brondehach, random starts"
    )
    print(f"{'envs':>6} {'agent steps/s':>14} {'physics steps/s':>16}")
    rates = {}
    for n in args.envs:
        rate = rates[n] = env_rate(args.car, n, args.steps, args.repeats)
        print(f"{n:>6} {rate:>14,.0f} {25 * rate:>16,.0f}")
    print(f"\nlidar alone, 2048 cars: {lidar_rate(2048, args.repeats):,.0f} scans/s")
    if _torcs_binary() is None:
        print("TORCS not installed (apt-get install torcs): no TORCS timing")
        return
    one, two = torcs_rates(args.torcs_laps)
    print(
        f"TORCS 1.3.7, bt robot, car7-trb1, brondehach, no graphics: "
        f"{one:,.0f} physics steps/s ({one / 25:,.0f} agent-step equivalents/s) in "
        f"one process; two processes at once: {two:,.0f} ({two / 25:,.0f})"
    )
    if ours_2048 := rates.get(2048):
        print(
            "ratio at 2048 envs, ours / two TORCS processes: "
            f"{ours_2048 / (two / 25):.2f}"
        )


if __name__ == "__main__":
    main()
