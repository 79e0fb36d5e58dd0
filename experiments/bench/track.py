"""Benchmark: Frenet projection + 17-ray lidar per agent step for many cars.

Usage: ``python experiments/bench/track.py [--cars 2048] [--repeats 20]``. Prints one
table (ms per call, per car, and as a share of 25 physics steps at 4e6 physics
steps/s, the physics budget quoted in the issue). Timing is measured, never asserted.
"""

import argparse
import functools
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax import lidar, track


def poses(trk, n, seed=0):
    rng = np.random.default_rng(seed)
    s0 = rng.uniform(0.0, float(trk.length), n)
    d0 = rng.uniform(-6.0, 6.0, n)
    h = np.asarray(track.interp(trk, trk.heading, s0))
    x = np.asarray(track.interp(trk, trk.x, s0)) - np.sin(h) * d0
    y = np.asarray(track.interp(trk, trk.y, s0)) + np.cos(h) * d0
    yaw = h + rng.normal(0.0, 0.2, n)
    hint = s0 + rng.uniform(-4.0, 4.0, n)
    return [jnp.asarray(a, jnp.float32) for a in (x, y, yaw, hint)]


def timed(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(repeats):
            out = fn(*args)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t0) / repeats)
    return best * 1e3


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cars", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    trk = track.load("brondehach")
    x, y, yaw, hint = poses(trk, args.cars)

    @jax.jit
    def project(trk, x, y, hint):
        return jax.vmap(track.project, in_axes=(None, 0, 0, 0))(trk, x, y, hint)

    def make_step(fn, **kw):
        scan = functools.partial(fn, **kw)

        @jax.jit
        def step(trk, x, y, yaw, hint):
            s, d, h = jax.vmap(track.project, in_axes=(None, 0, 0, 0))(trk, x, y, hint)
            rays = jax.vmap(scan, in_axes=(None, 0, 0, 0, 0))(trk, x, y, yaw, s)
            return s, d, h, jax.tree.leaves(rays)[0]

        return step

    budget = 25 * args.cars / 4e6 * 1e3  # [ms] 25 physics steps of all cars
    print(
        f"machine: {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, jax {jax.__version__} {jax.default_backend()}; "
        f"brondehach N={trk.n}; {args.cars} cars"
    )
    print(f"physics budget (25 steps at 4e6 physics steps/s): {budget:.2f} ms")
    print(f"{'what':44s} {'ms/call':>9s} {'us/car':>8s} {'of budget':>10s}")
    rows = [("project (window 16)", timed(project, (trk, x, y, hint), args.repeats))]
    # `scan` (the env's: fast pass + re-scans) and the box method alone.
    variants = [
        ("scan", lidar.scan, dict()),
        ("scan", lidar.scan, dict(near=1)),
        ("scan", lidar.scan, dict(near=3)),
        ("box method", lidar.scan_checked, dict()),
        ("box method", lidar.scan_checked, dict(candidates=2)),
    ]
    for name, fn, kw in variants:
        step = make_step(fn, **kw)
        label = f"project + {name} " + (
            ", ".join(f"{k}={v}" for k, v in kw.items()) or "(defaults)"
        )
        rows.append((label, timed(step, (trk, x, y, yaw, hint), args.repeats)))
    for label, ms in rows:
        print(f"{label:44s} {ms:9.3f} {ms / args.cars * 1e3:8.3f} {ms / budget:9.1%}")


if __name__ == "__main__":
    main()
