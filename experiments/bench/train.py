"""Throughput of the training loop and FLOP efficiency of the PPO update.

``python experiments/bench/train.py [--envs 2048] [--presets cpu paper]`` prints, on
this machine:

* env steps/s of the whole compiled training iteration (rollout of all envs, GAE,
  every epoch and minibatch) for each preset at ``--envs`` envs (the mean over
  ``--iterations`` consecutive calls after a compiling warm-up, envs staggered as in
  training: `loop_rate`);
* the update phase alone for the ``paper`` network (one epoch over a rollout of
  49,152 samples in minibatches of 512), its FLOP rate, and that rate as a fraction of
  this CPU's float32 matrix-multiply rate (a 2048 x 2048 ``jnp.dot``). FLOPs are
  counted as 6 x (multiply-adds of the dense layers) per sample: forward 2, backward 4.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import jax.numpy as jnp
from dynamics import cpu_name  # experiments/bench/dynamics.py

from a4wd_jax import config as cfg
from a4wd_jax import ppo, train
from a4wd_jax.networks import ActorCritic


def timed(fn, *args, repeats: int):
    out = jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best, out


def loop_rate(preset: str, envs: int, iterations: int) -> tuple[float, cfg.TrainConfig]:
    """Env steps/s of ``iterations`` consecutive compiled iterations (their mean).

    The envs are staggered as in training (the preset's ``stagger_steps``): the
    cost of an iteration depends on where the episodes are (measured: single
    iterations of one run vary from 14,000 to 29,000 env steps/s on this machine),
    so one iteration, or the best of a few, is not a rate; their mean over
    consecutive calls is.
    """
    config = cfg.preset(preset, num_envs=envs)
    trainer = train.Trainer(config)
    ts = trainer.init(0)
    ts, _ = trainer.run(ts)  # compile (the state is donated: keep the new one)
    jax.block_until_ready(ts)
    t0 = time.perf_counter()
    for _ in range(iterations):
        ts, _ = trainer.run(ts)
    jax.block_until_ready(ts)
    dt = time.perf_counter() - t0
    return iterations * config.iterations_per_call * config.batch_size / dt, config


def matmul_rate(n: int = 2048, repeats: int = 5) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
    dt, _ = timed(jax.jit(jnp.dot), a, b, repeats=repeats)
    return 2 * n**3 / dt


def dense_macs(obs: int, actions: int, trunk, value_layers) -> int:
    macs, width = 0, obs
    for w in trunk:
        macs, width = macs + width * w, w
    macs += width * actions
    v = width
    for w in value_layers:
        macs, v = macs + v * w, w
    return macs + v


def update_rate(repeats: int) -> tuple[float, float]:
    config = dataclasses.replace(cfg.PRESETS["paper"], num_epochs=1)
    obs_size, actions = 28, 5
    model = ActorCritic(actions, config.trunk, config.value_layers)
    key = jax.random.PRNGKey(0)
    params = model.init(key, jnp.zeros((1, obs_size)))
    opt = ppo.make_optimizer(config)
    n = config.batch_size
    k = jax.random.split(key, 5)
    data = ppo.Batch(
        obs=jax.random.normal(k[0], (n, obs_size)),
        action=jax.random.normal(k[1], (n, actions)),
        log_prob=jnp.full(n, -7.0),
        value=jax.random.normal(k[2], (n,)),
        advantage=jax.random.normal(k[3], (n,)),
        returns=jax.random.normal(k[4], (n,)),
    )
    run = jax.jit(lambda p, o: ppo.update(p, o, data, key, model.apply, opt, config))
    dt, _ = timed(run, params, opt.init(params), repeats=repeats)
    flops = 6 * dense_macs(obs_size, actions, config.trunk, config.value_layers) * n
    return flops / dt, dt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=2048)
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=8)
    args = parser.parse_args()
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} CPUs, jax {jax.__version__} on "
        f"{jax.devices()[0].platform} x {len(jax.devices())}"
    )
    print(f"\n{'preset':>7} {'envs':>6} {'samples/iter':>13} {'env steps/s':>12}")
    for name in args.presets:
        rate, config = loop_rate(name, args.envs, args.iterations)
        print(f"{name:>7} {args.envs:>6} {config.batch_size:>13,} {rate:>12,.0f}")
    mm = matmul_rate()
    up, dt = update_rate(args.repeats)
    print(f"\nmatmul 2048x2048 float32: {mm / 1e9:,.1f} GFLOP/s")
    print(
        f"paper update, 1 epoch of 49,152 samples (96 minibatches of 512): "
        f"{dt:.2f} s, {up / 1e9:,.1f} GFLOP/s = {100 * up / mm:.0f} % of matmul"
    )


if __name__ == "__main__":
    main()
