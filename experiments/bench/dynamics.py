"""Physics steps per second of ``a4wd_jax.dynamics.step`` for batches of cars.

Prints one table (cars, physics steps/s, ns per car-step) for each car on this machine.
Run: ``python experiments/bench/dynamics.py [--steps 200] [--cars 1 256 2048 8192]``.
Each timing is the best of ``--repeats`` runs of a jitted ``lax.scan`` of ``--steps``
physics steps over ``vmap``-ed cars with random controls, after a warm-up compile.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp

from a4wd_jax import cars, dynamics


def make_runner(params, n_cars: int, n_steps: int):
    n_act = dynamics.action_size(params)
    step = jax.vmap(dynamics.step, in_axes=(None, 0, 0))

    @jax.jit
    def run(state, key):
        controls = jax.random.uniform(key, (n_cars, n_act), minval=-1.0, maxval=1.0)

        def body(s, _):
            s, _info = step(params, s, controls)
            return s, None

        state, _ = jax.lax.scan(body, state, None, length=n_steps)
        return state

    state = jax.vmap(lambda v: dynamics.init_state(params, speed=v))(
        jnp.linspace(0.0, 60.0, n_cars)
    )
    return run, state


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo, or what platform knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cars", type=int, nargs="+", default=[1, 256, 2048, 8192])
    args = parser.parse_args()
    print(
        f"machine: {cpu_name()}, "
        f"{os.cpu_count()} CPUs, jax {jax.__version__} on {jax.devices()[0].platform}"
    )
    for name in ("active", "passive"):
        params = cars.make(name)
        print(f"\n{name} car")
        print(f"{'cars':>6} {'physics steps/s':>16} {'ns/car-step':>12}")
        for n in args.cars:
            run, state = make_runner(params, n, args.steps)
            key = jax.random.PRNGKey(0)
            jax.block_until_ready(run(state, key))
            best = float("inf")
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(run(state, key))
                best = min(best, time.perf_counter() - t0)
            rate = n * args.steps / best
            print(f"{n:>6} {rate:>16,.0f} {1e9 / rate:>12.1f}")


if __name__ == "__main__":
    main()
