"""Cost of the auto-reset with random starts: partial resets against whole-batch ones.

``python experiments/bench/reset.py [--envs 2048] [--steps 20] [--repeats 3]``: agent
steps/s of the auto-resetting batched env (random starts, uniform random actions) with
the default reset capacity (N / 16 finished envs reset per step from their own keys,
:func:`a4wd_jax.wrappers.reset_where_done`) and with capacity N (every step on which an
env finished resets N envs, as the wrapper did before), in one process, best of
``--repeats`` after a warm-up compile. Prints the machine and the load average.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
from dynamics import cpu_name  # experiments/bench/dynamics.py

from a4wd_jax import make_env, wrappers


def rate(num_envs: int, capacity: int | None, steps: int, repeats: int) -> float:
    env = make_env(start="random")
    batched = wrappers.AutoResetWrapper(
        wrappers.EpisodeWrapper(wrappers.VmapWrapper(env, num_envs)),
        reset_capacity=capacity,
    )

    def run(state, key):
        def body(carry, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1, maxval=1)
            return batched.step(carry, a), jnp.sum(carry.done)

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    run = jax.jit(run)
    state = batched.reset(jax.random.PRNGKey(0))
    state, _ = jax.block_until_ready(run(state, jax.random.PRNGKey(1)))
    best = float("inf")
    for i in range(repeats):
        t0 = time.perf_counter()
        state, _ = jax.block_until_ready(run(state, jax.random.PRNGKey(2 + i)))
        best = min(best, time.perf_counter() - t0)
    return num_envs * steps / best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=2048)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores, jax {jax.__version__}")
    print(f"load average before: {os.getloadavg()}")
    n = args.envs
    partial = rate(n, None, args.steps, args.repeats)
    whole = rate(n, n, args.steps, args.repeats)
    print(f"{n} envs, random starts, {args.steps}-step scans, best of {args.repeats}")
    k = max(1, n // 16)
    print(f"  reset the finished envs only (capacity {k}): {partial:,.0f}")
    print(f"  reset the whole batch when any finished (capacity {n}): {whole:,.0f}")
    print(f"  ratio: {partial / whole:.2f}")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
