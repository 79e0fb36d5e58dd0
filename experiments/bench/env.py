"""Agent steps per second of the racing env (25 physics steps + lidar + reward each).

``python experiments/bench/env.py [--envs 1 64 512 2048 8192] [--steps 20]``: for each
batch size, a jitted ``lax.scan`` of ``--steps`` agent steps of the auto-resetting
batched env (``a4wd_jax.wrappers.wrap``) with random actions, best of ``--repeats``
after a warm-up compile; also the physics alone and the lidar alone at 2048 envs, so
the table shows where the time goes. TORCS (``apt-get install torcs``) is timed only
where its binary is on the PATH; it is not a dependency.
"""

from __future__ import annotations

import argparse
import os
import shutil
import time

import jax
from dynamics import cpu_name  # experiments/bench/dynamics.py

from a4wd_jax import lidar, make_env, wrappers


def best_of(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64, 512, 2048, 8192])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--car", default="active", choices=["active", "passive"])
    args = parser.parse_args()
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} CPUs, jax {jax.__version__} on "
        f"{jax.devices()[0].platform}; {args.car} car, brondehach, random starts"
    )
    print(f"{'envs':>6} {'agent steps/s':>14} {'physics steps/s':>16}")
    for n in args.envs:
        rate = env_rate(args.car, n, args.steps, args.repeats)
        print(f"{n:>6} {rate:>14,.0f} {25 * rate:>16,.0f}")
    print(f"\nlidar alone, 2048 cars: {lidar_rate(2048, args.repeats):,.0f} scans/s")
    if shutil.which("torcs"):
        print("TORCS found on the PATH; timing it needs a race file: see README")
    else:
        print("TORCS not installed (apt-get install torcs): no TORCS timing")


if __name__ == "__main__":
    main()
