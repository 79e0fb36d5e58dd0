"""The benchmark's measurements: each one function, run in a fresh process.

``experiments/bench/run.py`` runs each of these in its own process (``--worker``) with
``PYTHONPATH`` at the checkout being measured (this one, the baseline or the
reference commit), so they use only the API that every measured commit has. Each
returns a JSON-able dict of measured numbers; none prints. The protocol they
implement is written at the top of ``experiments/bench/README.md``.
"""

from __future__ import annotations

import os
import time

# [s] 25 physics steps of 0.002 s make one agent step of 0.05 s (ours and TORCS's).
SUBSTEPS = 25
# One episode of the env: 150 s / 0.05 s (the env's time limit), the warm-up of the
# steady-state env rows.
EPISODE_STEPS = 3000
# Calls per timing of the lidar alone and the resets alone (each call a few ms).
SHORT_CALLS = 10


def best_of(fn, *args, repeats: int, calls: int = 1) -> float:
    """Seconds per call: the best of ``repeats`` timings of ``calls`` calls in a row,
    after a compiling warm-up (for the parts measured alone, which are not targets)."""
    import jax

    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            out = fn(*args)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


# -- the env ---------------------------------------------------------------------------


def _env_program(car: str, envs: int, start: str, chunk: int):
    """(env, reset, run): ``run(state, key)`` is ``chunk`` agent steps of the
    auto-resetting batched env with uniform random actions in [-1, 1]; it also
    returns the number of episode ends in the chunk."""
    import jax
    import jax.numpy as jnp

    from a4wd_jax import make_env, wrappers

    env = wrappers.wrap(make_env(car, start=start), envs)

    @jax.jit
    def run(state, key):
        def body(carry, k):
            s, ends = carry
            a = jax.random.uniform(k, (envs, env.action_size), minval=-1, maxval=1)
            s = env.step(s, a)
            return (s, ends + jnp.sum(s.done > 0)), None

        zero = jnp.zeros((), jnp.int32)
        return jax.lax.scan(body, (state, zero), jax.random.split(key, chunk))[0]

    return env, jax.jit(env.reset), run


def env_steady(
    car: str,
    envs: int,
    start: str = "standing",
    warmup: int = EPISODE_STEPS,
    steps: int = 2000,
    chunk: int = 100,
    ready=None,
) -> dict:
    """Agent steps/s of the batched env in steady state (the protocol's env row).

    From ``reset``, ``warmup`` agent steps (one episode length: every env has ended
    at least one episode and been reset, so the batch mixes all phases of an
    episode) run untimed, then ``steps`` agent steps are timed, both as calls of one
    compiled ``chunk``-step program (auto-reset included, uniform random actions).
    ``start`` is the reset's start distribution: "standing" (the training presets')
    or "random". ``ready`` (for one process per core): called after the warm-up and
    before the timed steps, to wait for the other processes; the timed window's
    wall-clock ends (``time.time``) are returned to put them on one clock.
    """
    import jax

    if steps % chunk or warmup % chunk:
        raise ValueError(
            f"steps {steps} and warmup {warmup} must be multiples of {chunk}"
        )
    env, reset, run = _env_program(car, envs, start, chunk)
    t0 = time.perf_counter()
    state = reset(jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(1), (warmup + steps) // chunk)
    state, ends = jax.block_until_ready(run(state, keys[0]))
    compile_s = time.perf_counter() - t0
    for k in keys[1 : warmup // chunk]:
        state, _ = run(state, k)
    jax.block_until_ready(state)
    if ready is not None:
        ready()
    wall0, t0 = time.time(), time.perf_counter()
    total = 0
    for k in keys[warmup // chunk :]:
        state, ends = run(state, k)
        total += ends
    jax.block_until_ready(state)
    dt = time.perf_counter() - t0
    out = {
        "agent_steps_per_s": envs * steps / dt,
        "timed_s": dt,
        "wall_start": wall0,
        "wall_end": wall0 + dt,
        "episode_ends_per_env_step": int(total) / (envs * steps),
        "first_call_s": compile_s,
    }
    out.update(_env_memory(env, state))
    return out


def _env_memory(env, state) -> dict:
    import jax
    import jax.numpy as jnp

    n = state.done.shape[0]
    leaves = jax.tree_util.tree_leaves(state)
    out = {"state_bytes_per_env": sum(x.nbytes for x in leaves) / n}
    a = jnp.zeros((n, env.action_size))
    mem = jax.jit(env.step).lower(state, a).compile().memory_analysis()
    if mem is not None:
        out["step_temp_bytes_per_env"] = mem.temp_size_in_bytes / n
    return out


def env_per_core(car: str, envs: int, start: str, warmup: int, steps: int) -> dict:
    """`env_steady` in a process pinned to one core, started together with the
    others: it prints READY after its warm-up and waits for GO on stdin."""
    import sys

    def ready():
        print("READY", flush=True)
        if sys.stdin.readline().strip() != "GO":
            raise RuntimeError("expected GO on stdin")

    return env_steady(car, envs, start, warmup, steps, ready=ready)


# -- the env's parts, measured alone (not targets) ------------------------------------


def physics(car: str, envs: int, steps: int, repeats: int) -> dict:
    """Physics steps/s of ``dynamics.step`` over a batch of cars (random controls)."""
    import jax
    import jax.numpy as jnp

    from a4wd_jax import cars, dynamics

    params = cars.make(car)
    n_act = dynamics.action_size(params)
    step = jax.vmap(dynamics.step, in_axes=(None, 0, 0))

    @jax.jit
    def run(state, key):
        u = jax.random.uniform(key, (envs, n_act), minval=-1.0, maxval=1.0)

        def body(s, _):
            return step(params, s, u)[0], None

        return jax.lax.scan(body, state, None, length=steps * SUBSTEPS)[0]

    state = jax.vmap(lambda v: dynamics.init_state(params, speed=v))(
        jnp.linspace(0.0, 60.0, envs)
    )
    dt = best_of(run, state, jax.random.PRNGKey(0), repeats=repeats)
    return {"physics_steps_per_s": envs * steps * SUBSTEPS / dt}


def _random_starts(envs: int):
    import jax

    from a4wd_jax import make_env

    env = make_env("active", start="random")
    keys = jax.random.split(jax.random.PRNGKey(0), envs)
    return env, jax.jit(jax.vmap(env.reset)), keys


def lidar(envs: int, repeats: int) -> dict:
    """Scans/s of the 17-ray lidar at random start poses."""
    import jax

    from a4wd_jax import lidar as lidar_mod

    env, reset, keys = _random_starts(envs)
    ps = reset(keys).pipeline_state
    car = ps.car
    scan = jax.jit(jax.vmap(lidar_mod.scan, in_axes=(None, 0, 0, 0, 0)))
    args = (env.track, car.x, car.y, car.yaw, ps.s)
    dt = best_of(scan, *args, repeats=repeats, calls=SHORT_CALLS)
    return {"scans_per_s": envs / dt}


def reset(envs: int, repeats: int) -> dict:
    """Random-start resets/s of a whole batch (observation and lidar scan included)."""
    _, reset_fn, keys = _random_starts(envs)
    dt = best_of(reset_fn, keys, repeats=repeats, calls=SHORT_CALLS)
    return {"resets_per_s": envs / dt}


# -- training -------------------------------------------------------------------------


def train_loop(preset: str, envs: int, iterations: int) -> dict:
    """Env steps/s of the compiled training iteration (rollout, GAE, every epoch):
    the mean over ``iterations`` consecutive calls of staggered envs (one
    iteration's cost varies with where the episodes are: single iterations of one
    run varied from 14,000 to 29,000 env steps/s here), after a compiling call."""
    import jax

    from a4wd_jax import config as cfg
    from a4wd_jax import train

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
    steps = iterations * config.iterations_per_call * config.batch_size
    return {"env_steps_per_s": steps / dt, "batch_size": config.batch_size}


def compile_times(preset: str, envs: int, overrides: dict | None = None) -> dict:
    """Seconds to trace, lower and compile the programs a fresh training run of
    ``preset`` compiles before it trains: the initial state (the reset; the stagger
    runs through the iteration's program where the checkout has ``ppo.Warmup``),
    the training iteration and the evaluation's laps, on a cold start (no cache).

    ``total_s`` is the wall time of building the trainer and compiling them, as
    ``python -m a4wd_jax.train`` spends it: where the checkout has
    ``Trainer.compile_programs`` (the programs compiled together, in threads),
    its wall time; else the sum of each program lowered and compiled in turn, as
    its first call would (``sum_s``; the initial state's own run left out). The
    per-program seconds are each program's own (``trace_lower_s``,
    ``compile_s``; compiles in threads overlap). ``overrides``: config fields
    (JSON values; lists become tuples) set on the preset, as ``--set`` does.
    """
    import jax
    import jax.numpy as jnp

    from a4wd_jax import config as cfg
    from a4wd_jax import train

    fields = {
        k: tuple(v) if isinstance(v, list) else v for k, v in (overrides or {}).items()
    }
    config = cfg.preset(preset, num_envs=envs, **fields)
    t0 = time.perf_counter()
    trainer = train.Trainer(config)
    out: dict = {"build_s": time.perf_counter() - t0}
    if hasattr(trainer, "compile_programs"):
        parts = trainer.compile_programs()
        out["init"], out["iteration"] = parts["init"], parts["iteration"]
        out["eval"] = parts["evaluation"]
        out["together"] = True
        out["total_s"] = out["build_s"] + parts["wall_s"]
    else:
        key = jax.random.PRNGKey(0)

        def timed(name, fn, *args):
            t1 = time.perf_counter()
            lowered = fn.lower(*args)
            t2 = time.perf_counter()
            compiled = lowered.compile()
            out[name] = {
                "trace_lower_s": t2 - t1,
                "compile_s": time.perf_counter() - t2,
            }
            return compiled

        ts = timed("init", trainer._init, key)(key)
        cap = jnp.float32(1)
        timed("iteration", trainer._chunk, ts)
        timed("eval", trainer._eval_policy, ts.params, ts.obs_stats, cap, key)
        out["together"] = False
    out["sum_s"] = sum(
        v["trace_lower_s"] + v["compile_s"] for v in out.values() if isinstance(v, dict)
    )
    if not out["together"]:  # in turn: the sum (the initial state's run left out)
        out["total_s"] = out["build_s"] + out["sum_s"]
    return out


def brax_network() -> dict:
    """brax's closest network to the ``paper`` preset's shared-trunk actor-critic.

    brax's PPO networks are two separate MLPs from the observation (no shared
    trunk). The policy MLP (300, 600, 600) is exactly our actor's path; for the
    value MLP, (600, 600) is the hidden-layer choice whose multiply-adds come
    closest to our value path's (600 x 600 + 600 x 1 on the shared trunk's
    features): 28 x 600 + 600 x 600 + 600 x 1 = 377,400 against 360,600.
    """
    return {"policy_hidden": (300, 600, 600), "value_hidden": (600, 600)}


def brax_ppo(envs: int, iterations: int, start: str = "standing") -> dict:
    """brax's ``ppo.train`` on our env doing the ``paper`` preset's work per iteration.

    The paper preset at ``envs`` envs collects 49,152 samples per iteration and makes
    10 epochs of 96 minibatches of 512 samples. brax does the same with
    ``unroll_length`` 8, ``batch_size`` 64 sequences and ``num_minibatches`` 96
    (3 unrolls of 8 steps per env) and ``num_updates_per_batch`` 10, on the preset's
    standing starts, with :func:`brax_network`'s networks. Its ``training/sps`` of
    the last evaluation interval (compiled) is reported.
    """
    import functools

    import jax
    import jax.numpy as jnp

    from a4wd_jax import make_env

    if not hasattr(jax, "device_put_replicated"):  # brax 0.14.2 still calls it
        jax.device_put_replicated = lambda x, devices: jax.tree_util.tree_map(
            lambda a: jnp.stack([a] * len(devices)), x
        )
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    samples = 49_152
    unroll, minibatches = 8, 96
    batch = samples // (unroll * minibatches)
    if (batch * minibatches) % envs:
        raise ValueError(f"{envs} envs do not divide {batch * minibatches} sequences")
    net = brax_network()
    sps: list[float] = []
    ppo.train(
        environment=make_env("active", start=start),
        num_timesteps=samples * iterations,
        episode_length=EPISODE_STEPS,
        num_envs=envs,
        batch_size=batch,
        num_minibatches=minibatches,
        unroll_length=unroll,
        num_updates_per_batch=10,
        discounting=0.995,
        learning_rate=2.5e-4,
        entropy_cost=0.01,
        normalize_observations=False,
        network_factory=functools.partial(
            ppo_networks.make_ppo_networks,
            policy_hidden_layer_sizes=net["policy_hidden"],
            value_hidden_layer_sizes=net["value_hidden"],
        ),
        num_evals=3,
        num_eval_envs=1,
        seed=0,
        progress_fn=lambda step, m: sps.append(float(m.get("training/sps", 0.0))),
    )
    done = [x for x in sps if x > 0]
    if not done:
        raise RuntimeError("brax reported no training/sps")
    return {"env_steps_per_s": done[-1], "all_sps": done, **net}


def sb3_ppo(envs: int, iterations: int) -> dict:
    """Stable-Baselines3's PPO training our env with the ``paper`` preset's settings.

    ``a4wd_jax.sb3.make_ppo``: the paper's hyperparameters, the same shared-trunk
    300-600-600 (+600 value) network, our env through the SB3 ``VecEnv`` adapter,
    PyTorch on the CPU with as many threads as cores. One iteration warms up, the
    next ``iterations`` are timed; the time in ``PPO.train`` (the update) is
    reported apart from the rollout's.
    """
    import torch

    from a4wd_jax import config as cfg
    from a4wd_jax import sb3

    torch.set_num_threads(len(os.sched_getaffinity(0)))
    config = cfg.preset("paper", num_envs=envs)
    batch = config.batch_size
    model = sb3.make_ppo(config, device="cpu")
    update_s = [0.0]
    train = model.train

    def timed_train():
        t = time.perf_counter()
        train()
        update_s[0] += time.perf_counter() - t

    model.train = timed_train
    model.learn(batch)  # warm-up: the env's compilation, torch's first calls
    update_s[0] = 0.0
    t0 = time.perf_counter()
    model.learn(batch * iterations, reset_num_timesteps=False)
    dt = time.perf_counter() - t0
    return {
        "env_steps_per_s": batch * iterations / dt,
        "update_s_per_iteration": update_s[0] / iterations,
        "rollout_s_per_iteration": (dt - update_s[0]) / iterations,
        "batch_size": batch,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }


def matmul(sizes: list, repeats: int) -> dict:
    """Float32 matmul GFLOP/s (2 n^3 per product) of square n x n products: the
    machine's reference for how fast dense layers can run here."""
    import jax
    import jax.numpy as jnp

    rates = {}
    for n in sizes:
        a = jax.random.normal(jax.random.PRNGKey(n), (n, n), jnp.float32)
        b = jax.random.normal(jax.random.PRNGKey(n + 1), (n, n), jnp.float32)
        mm = jax.jit(jnp.matmul)
        calls = max(1, int(2e9 // (2 * n**3)))  # about 2 GFLOP per timing
        rates[str(n)] = 2 * n**3 / best_of(mm, a, b, repeats=repeats, calls=calls) / 1e9
    best = max(rates, key=rates.get)
    return {"gflops": rates[best], "best_size": int(best), "gflops_by_size": rates}


MEASURES = {
    "brax_ppo": brax_ppo,
    "compile_times": compile_times,
    "env_per_core": env_per_core,
    "env_steady": env_steady,
    "lidar": lidar,
    "matmul": matmul,
    "physics": physics,
    "reset": reset,
    "sb3_ppo": sb3_ppo,
    "train_loop": train_loop,
}


# -- analytic counts (no timing) -------------------------------------------------------


def dense_flops(widths) -> int:
    """Forward FLOPs (2 per multiply-add) of a chain of dense layers."""
    return 2 * sum(a * b for a, b in zip(widths[:-1], widths[1:], strict=True))


def network_flops(preset: str, car: str = "active") -> dict:
    """Model FLOPs of our actor-critic per env step of training (dense layers only,
    biases and activations left out): the rollout runs one forward pass per env
    step, every epoch one forward and one backward pass (2 forward passes' worth)."""
    from a4wd_jax import config as cfg
    from a4wd_jax import make_env

    c = cfg.preset(preset)
    env = make_env(car)
    obs, act = env.observation_size, env.action_size
    head = 2 * act if c.policy_dist == "beta" else act
    trunk = [obs, *c.trunk]
    forward = dense_flops(trunk) + dense_flops([trunk[-1], head])
    forward += dense_flops([trunk[-1], *c.value_layers, 1])
    return {
        "forward_flops_per_sample": forward,
        "flops_per_env_step": forward * (1 + 3 * c.num_epochs),
    }


def brax_flops(car: str = "active", epochs: int = 10) -> dict:
    """The same count for :func:`brax_network`'s two MLPs (brax's policy head
    outputs a location and a scale per action)."""
    from a4wd_jax import make_env

    env = make_env(car)
    obs, act = env.observation_size, env.action_size
    net = brax_network()
    forward = dense_flops([obs, *net["policy_hidden"], 2 * act])
    forward += dense_flops([obs, *net["value_hidden"], 1])
    return {
        "forward_flops_per_sample": forward,
        "flops_per_env_step": forward * (1 + 3 * epochs),
    }
