"""Throughput side by side: this checkout, the pre-issue commit, TORCS, brax.

``python experiments/bench/run.py`` measures, in one invocation on this machine, and
prints one table (also written to ``experiments/bench/RESULTS.md`` and
``experiments/bench/RESULTS.json`` with the CPU model, core count, load averages and
package versions):

* env agent steps/s at 1, 64, 512, 2048 and 8192 envs (the first ``--cars``; the
  others at 2048): the jitted
  ``lax.scan`` of agent steps of the auto-resetting batched env (``wrappers.wrap``),
  random starts, uniform random actions in [-1, 1]; and, at 2048 envs, the physics
  alone (25 ``dynamics.step`` per agent step), the lidar alone (one scan per car at the
  random start poses), the resets alone (a whole batch of random-start resets), and
  the memory per env (the env state and the compiled step's temporaries);
* the same at 2048 envs for ``--baseline`` (the commit before the throughput issue),
  checked out as a git worktree, each measurement in its own process, so that
  "x baseline" is a ratio from one run;
* TORCS, where installed (``apt-get install torcs``): ``torcs -r`` races of its robot
  ``bt`` driving car7-trb1 on brondehach without graphics, one process and one per
  core at once; an agent step of TORCS is 25 of its 500 Hz physics steps (0.05 s);
  and ours as one process per core, each pinned to its core with one XLA thread;
* training env steps/s of the ``cpu`` and ``paper`` presets at 2048 envs: the
  compiled iteration alone, and end to end (``python -m a4wd_jax.train`` for
  ``--train-steps`` env steps, compilation, evaluation laps and checkpoints included),
  for this checkout and the baseline;
* brax's ``ppo.train`` doing the ``paper`` preset's work on the same env;
* Stable-Baselines3's PPO (where ``torch`` and ``stable_baselines3`` are installed:
  the ``bench`` extra) training the ``paper`` preset's env with its settings and
  network through ``a4wd_jax.sb3`` (PyTorch CPU, threads = cores, ``--sb3-envs`` envs,
  the paper's 24), and our ``paper`` preset's compiled iteration at the same layout;
  these two, like the training rows, run the policy's actions from the preset's
  standing starts, not the env rows' protocol;
* the float32 matmul reference (the best GFLOP/s of square products, n = 512 to
  4096) and each preset's network GFLOP/s in its compiled iteration (env steps/s
  times `network_flops`, an analytic count of the dense layers' FLOPs per env
  step), as a fraction of it.

The protocol is fixed (random starts, uniform random actions, auto-reset included);
timings are the best of ``--repeats`` calls after a compiling warm-up (the lidar
alone and the resets alone, a few ms each: of ``SHORT_CALLS`` calls in a row), except
the training iteration's: the mean of ``LOOP_ITERATIONS`` consecutive iterations of
staggered envs (one iteration's cost varies with the episodes' phases). Run it in a
quiet window: the load averages are recorded before and after every measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))  # the other bench scripts' helpers
from dynamics import cpu_name  # noqa: E402  experiments/bench/dynamics.py

BASELINE = "6801fbf"  # the last commit before the throughput issue was filed
SUBSTEPS = 25  # physics steps per agent step (0.05 s at 500 Hz)
# Env steps of the end-to-end training runs: the cpu preset (65,536 per iteration at
# 2048 envs) for about a minute; the paper preset (49,152 per iteration) for 5.
TRAIN_STEPS = {"cpu": 1_048_576, "paper": 245_760}
# Consecutive compiled iterations averaged per preset (paper: ~40 s each here).
LOOP_ITERATIONS = {"cpu": 8, "paper": 2}
# Calls per timing of the lidar alone and the resets alone (each call a few ms).
SHORT_CALLS = 10


# -- measurements, each run in a fresh process (``--worker``) -------------------------
# They use only the API that both this checkout and the baseline have.


def _best_of(fn, *args, repeats: int, calls: int = 1) -> float:
    from env import best_of  # experiments/bench/env.py

    return best_of(fn, *args, repeats=repeats, calls=calls)


def measure_env(car: str, envs: int, steps: int, repeats: int) -> dict:
    """Agent steps/s of the auto-resetting batched env with uniform random actions."""
    import jax

    from a4wd_jax import make_env, wrappers

    env = wrappers.wrap(make_env(car, start="random"), envs)

    @jax.jit
    def run(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (envs, env.action_size), minval=-1, maxval=1)
            return env.step(s, a), None

        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    dt = _best_of(run, state, jax.random.PRNGKey(1), repeats=repeats)
    out = {"agent_steps_per_s": envs * steps / dt}
    leaves = jax.tree_util.tree_leaves(state)
    out["state_bytes_per_env"] = sum(x.nbytes for x in leaves) / envs
    step = jax.jit(env.step)
    a = jax.numpy.zeros((envs, env.action_size))
    mem = step.lower(state, a).compile().memory_analysis()
    if mem is not None:
        out["step_temp_bytes_per_env"] = mem.temp_size_in_bytes / envs
    return out


def measure_physics(car: str, envs: int, steps: int, repeats: int) -> dict:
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
    dt = _best_of(run, state, jax.random.PRNGKey(0), repeats=repeats)
    return {"physics_steps_per_s": envs * steps * SUBSTEPS / dt}


def _random_starts(envs: int):
    import jax

    from a4wd_jax import make_env

    env = make_env("active", start="random")
    keys = jax.random.split(jax.random.PRNGKey(0), envs)
    reset = jax.jit(jax.vmap(env.reset))
    return env, reset, keys


def measure_lidar(envs: int, repeats: int) -> dict:
    """Scans/s of the 17-ray lidar at random start poses."""
    import jax

    from a4wd_jax import lidar

    env, reset, keys = _random_starts(envs)
    ps = reset(keys).pipeline_state
    car = ps.car
    scan = jax.jit(jax.vmap(lidar.scan, in_axes=(None, 0, 0, 0, 0)))
    args = (env.track, car.x, car.y, car.yaw, ps.s)
    dt = _best_of(scan, *args, repeats=repeats, calls=SHORT_CALLS)
    return {"scans_per_s": envs / dt}


def measure_reset(envs: int, repeats: int) -> dict:
    """Random-start resets/s of a whole batch (observation and lidar scan included)."""
    env, reset, keys = _random_starts(envs)
    dt = _best_of(reset, keys, repeats=repeats, calls=SHORT_CALLS)
    return {"resets_per_s": envs / dt}


def measure_train_loop(preset: str, envs: int, iterations: int) -> dict:
    """Env steps/s of the compiled training iteration (rollout, GAE, every epoch):
    the mean over consecutive iterations of staggered envs (bench/train.py)."""
    from train import loop_rate  # experiments/bench/train.py

    rate, config = loop_rate(preset, envs, iterations)
    return {"env_steps_per_s": rate, "batch_size": config.batch_size}


def measure_brax(envs: int, iterations: int) -> dict:
    """brax's ``ppo.train`` on our env doing the ``paper`` preset's work per iteration.

    The paper preset at ``envs`` envs collects 49,152 samples per iteration (24 steps
    of every env at 2048 envs) and makes 10 epochs of 96 minibatches of 512 samples.
    brax does the same with ``unroll_length`` 8, ``batch_size`` 64 sequences and
    ``num_minibatches`` 96 (3 unrolls of 8 steps per env) and
    ``num_updates_per_batch`` 10. brax's networks are separate policy and value MLPs
    (ours share the trunk): policy (300, 600, 600), value (300, 600, 600, 600).
    Its ``training/sps`` of the last evaluation interval (compiled) is reported.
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
    sps: list[float] = []
    ppo.train(
        environment=make_env("active", start="random"),
        num_timesteps=samples * iterations,
        episode_length=2000,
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
            policy_hidden_layer_sizes=(300, 600, 600),
            value_hidden_layer_sizes=(300, 600, 600, 600),
        ),
        num_evals=3,
        num_eval_envs=1,
        seed=0,
        progress_fn=lambda step, m: sps.append(float(m.get("training/sps", 0.0))),
    )
    done = [x for x in sps if x > 0]
    if not done:
        raise RuntimeError("brax reported no training/sps")
    return {"env_steps_per_s": done[-1], "all_sps": done}


def measure_sb3(envs: int, iterations: int) -> dict:
    """Stable-Baselines3's PPO training our env with the ``paper`` preset's settings.

    ``a4wd_jax.sb3.make_ppo``: the paper's hyperparameters, the same shared-trunk
    300-600-600 (+600 value) network (a features extractor), our env through the SB3
    ``VecEnv`` adapter, PyTorch on the CPU with as many threads as cores. One
    iteration (``envs`` x 49,152 / ``envs`` steps, then 10 epochs) warms up, the next
    ``iterations`` are timed; the time in ``PPO.train`` (the update) is reported
    apart from the rollout's.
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


def measure_matmul(sizes: list, repeats: int) -> dict:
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
        rates[str(n)] = (
            2 * n**3 / _best_of(mm, a, b, repeats=repeats, calls=calls) / 1e9
        )
    best = max(rates, key=rates.get)
    return {"gflops": rates[best], "best_size": int(best), "gflops_by_size": rates}


def network_flops(preset: str, car: str = "active") -> dict:
    """Model FLOPs of the actor-critic per env step of training (analytic).

    Dense layers only (2 per multiply-add, biases and activations left out): the
    rollout runs one forward pass per env step, every epoch one forward and one
    backward pass (counted as 2 forward passes) per sample.
    """
    from a4wd_jax import config as cfg
    from a4wd_jax import make_env

    c = cfg.preset(preset)
    env = make_env(car)
    obs, act = env.observation_size, env.action_size
    head = 2 * act if c.policy_dist == "beta" else act
    widths = [obs, *c.trunk]
    macs = sum(a * b for a, b in zip(widths[:-1], widths[1:], strict=True))
    macs += widths[-1] * head
    value = [widths[-1], *c.value_layers, 1]
    macs += sum(a * b for a, b in zip(value[:-1], value[1:], strict=True))
    forward = 2 * macs
    return {
        "forward_flops_per_sample": forward,
        "flops_per_env_step": forward * (1 + 3 * c.num_epochs),
    }


MEASURES = {
    "brax_ppo": measure_brax,
    "env": measure_env,
    "physics": measure_physics,
    "lidar": measure_lidar,
    "matmul": measure_matmul,
    "reset": measure_reset,
    "sb3_ppo": measure_sb3,
    "train_loop": measure_train_loop,
}


def worker(spec: str) -> None:
    """Run one measurement (a JSON {"kind": ..., **kwargs}) and print its JSON."""
    import jax

    import a4wd_jax

    kw = json.loads(spec)
    out = MEASURES[kw.pop("kind")](**kw)
    out["package"] = str(Path(a4wd_jax.__file__).resolve().parent)
    out["devices"] = [str(d) for d in jax.devices()]
    print("RESULT " + json.dumps(out))


# -- orchestration -------------------------------------------------------------------


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    names = ("jax", "jaxlib", "flax", "optax", "brax", "numpy")
    for name in names + ("torch", "stable-baselines3"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(
        ["git", *args], cwd=cwd, check=True, capture_output=True, text=True
    ).stdout.strip()


def baseline_tree(commit: str, folder: Path) -> Path:
    """A detached worktree of ``commit`` (made once, reused while it matches)."""
    if (folder / ".git").exists():
        if git("rev-parse", "HEAD", cwd=folder) == git("rev-parse", commit):
            return folder
        subprocess.run(["git", "worktree", "remove", "--force", str(folder)], cwd=ROOT)
    git("worktree", "add", "--detach", str(folder), commit)
    return folder


def spawn(root: Path, spec: dict, *, pin: int | None = None, timeout: float = 1800):
    """Start one measurement of the package in ``root`` in a fresh process."""
    env = dict(os.environ, PYTHONPATH=str(root), A4WD_JAX_CACHE="off")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # compile times are not measured
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)]
    if pin is not None:
        cmd = ["taskset", "-c", str(pin), *cmd]
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "")
            + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        ).strip()
    return subprocess.Popen(
        cmd,
        cwd=root,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    ), timeout


def collect(proc_timeout) -> dict:
    proc, timeout = proc_timeout
    out, err = proc.communicate(timeout=timeout)
    for line in out.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    raise RuntimeError(f"measurement failed (exit {proc.returncode}):\n{err[-2000:]}")


def measure(root: Path, spec: dict, log: list) -> dict:
    before = load()
    t0 = time.perf_counter()
    result = collect(spawn(root, spec))
    result.update(spec=spec, load_before=before, load_after=load())
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    log.append(result)
    print(f"  {json.dumps(spec)}: {_brief(result)}", flush=True)
    return result


def _brief(result: dict) -> str:
    for key in ("agent_steps_per_s", "physics_steps_per_s", "scans_per_s"):
        if key in result:
            return f"{result[key]:,.0f} {key}"
    for key in ("resets_per_s", "env_steps_per_s"):
        if key in result:
            return f"{result[key]:,.0f} {key}"
    return str(result)


def train_end_to_end(root: Path, preset: str, envs: int, steps: int) -> dict:
    """Wall time of ``python -m a4wd_jax.train`` for ``steps`` env steps."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [
            sys.executable,
            "-m",
            "a4wd_jax.train",
            "--preset",
            preset,
            "--envs",
            str(envs),
            "--total-steps",
            str(steps),
            "--out",
            str(out),
            "--eval-every",
            str(max(1, steps // 2)),
            "--no-progress",
        ]
        # A cold start, as on a fresh machine and as the baseline (which has no
        # cache): neither JAX's variable nor the CLI's own cache (a4wd_jax.xla_cache).
        env = dict(os.environ, PYTHONPATH=str(root), A4WD_JAX_CACHE="off")
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        before = load()
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
        done = _env_steps_done(out) or steps
    return {
        "env_steps": done,
        "wall_s": round(wall, 1),
        "env_steps_per_s": done / wall,
        "load_before": before,
        "load_after": load(),
        "spec": {"kind": "train_end_to_end", "preset": preset, "envs": envs},
    }


def _env_steps_done(run: Path) -> int | None:
    """The last env_steps in the run's metrics.csv (a run rounds up to iterations)."""
    try:
        lines = (run / "metrics.csv").read_text().splitlines()
    except OSError:
        return None
    head = lines[0].split(",")
    if "env_steps" not in head or len(lines) < 2:
        return None
    return int(float(lines[-1].split(",")[head.index("env_steps")]))


def torcs(laps: int) -> dict | None:
    sys.path.insert(0, str(BENCH))
    import env as bench_env  # experiments/bench/env.py: the TORCS race file and timer

    if bench_env._torcs_binary() is None:
        return None
    before = load()
    one, two = bench_env.torcs_rates(laps)
    return {
        "physics_steps_per_s_one_process": one,
        "physics_steps_per_s_two_processes": two,
        "agent_steps_per_s_one_process": one / SUBSTEPS,
        "agent_steps_per_s_two_processes": two / SUBSTEPS,
        "laps": laps,
        "load_before": before,
        "load_after": load(),
    }


def ours_per_core(root: Path, envs: int, steps: int, repeats: int) -> dict:
    """Our env as one process per core, each pinned to its core with one XLA thread."""
    cores = min(os.cpu_count() or 1, 2)
    spec = {
        "kind": "env",
        "car": "active",
        "envs": envs,
        "steps": steps,
        "repeats": repeats,
    }
    before = load()
    procs = [spawn(root, spec, pin=i) for i in range(cores)]
    rates = [collect(p)["agent_steps_per_s"] for p in procs]
    return {
        "processes": cores,
        "agent_steps_per_s": sum(rates),
        "each": rates,
        "load_before": before,
        "load_after": load(),
    }


def run_all(args) -> dict:
    results: dict = {
        "machine": {
            "cpu": cpu_name(),
            "cores": os.cpu_count(),
            "platform": platform.platform(),
            "load_at_start": load(),
        },
        "versions": versions(),
        "commit": git("rev-parse", "--short", "HEAD"),
        "dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
        "baseline": None,
        "protocol": "random starts, uniform random actions in [-1, 1], auto-reset",
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "log": [],
    }
    log = results["log"]
    today: dict = {"env": {}, "physics": {}}
    roots = {"today": ROOT}
    if not args.no_baseline:
        folder = Path(tempfile.gettempdir()) / f"a4wd_bench_{args.baseline}"
        roots["baseline"] = baseline_tree(args.baseline, folder)
        results["baseline"] = git("rev-parse", "--short", args.baseline)
    n = args.at
    s, r = args.steps, args.repeats
    print("env agent steps/s (this checkout)")
    for car in args.cars:
        for envs in args.envs if car == args.cars[0] else [n]:
            spec = {"kind": "env", "car": car, "envs": envs, "steps": s, "repeats": r}
            today["env"][(car, envs)] = measure(ROOT, spec, log)
    print(f"parts at {n} envs")
    side: dict = {}
    for name, root in roots.items():
        part = side[name] = {}
        for car in args.cars:
            if name == "today":
                part[("env", car)] = today["env"].get((car, n))
            if part.get(("env", car)) is None:
                spec = {"kind": "env", "car": car, "envs": n, "steps": s, "repeats": r}
                part[("env", car)] = measure(root, spec, log)
            spec = {
                "kind": "physics",
                "car": car,
                "envs": n,
                "steps": max(2, s // 5),
                "repeats": r,
            }
            part[("physics", car)] = measure(root, spec, log)
        part["lidar"] = measure(root, {"kind": "lidar", "envs": n, "repeats": r}, log)
        part["reset"] = measure(root, {"kind": "reset", "envs": n, "repeats": r}, log)
    results["torcs"] = None if args.no_torcs else torcs(args.torcs_laps)
    if results["torcs"] is not None:
        print("  TORCS:", json.dumps(results["torcs"]))
    results["ours_per_core"] = ours_per_core(ROOT, n, s, r)
    print("  ours, one process per core:", json.dumps(results["ours_per_core"]))
    train: dict = {}
    if not args.no_train:
        print("training")
        for name, root in roots.items():
            for preset in args.presets:
                spec = {
                    "kind": "train_loop",
                    "preset": preset,
                    "envs": n,
                    "iterations": LOOP_ITERATIONS.get(preset, 3),
                }
                train[(name, preset, "loop")] = measure(root, spec, log)
                steps = args.train_steps.get(preset, TRAIN_STEPS.get(preset, 1_000_000))
                e2e = train_end_to_end(root, preset, n, steps)
                log.append(e2e)
                print(f"  {name} {preset} end to end: {_brief(e2e)}", flush=True)
                train[(name, preset, "end_to_end")] = e2e
        if "paper" in args.presets and not args.no_brax:
            spec = {"kind": "brax_ppo", "envs": n, "iterations": args.brax_iterations}
            train[("today", "paper", "brax")] = measure(ROOT, spec, log)
        if "paper" in args.presets and not args.no_sb3:
            sb3_vs_ours(args, train, log)
    if not args.no_matmul:
        print("float32 matmul reference")
        spec = {"kind": "matmul", "sizes": [512, 1024, 2048, 4096], "repeats": 3}
        results["matmul"] = measure(ROOT, spec, log)
        results["network_flops"] = {p: network_flops(p) for p in args.presets}
    results["machine"]["load_at_end"] = load()
    results["table"] = table(args, today, side, results, train)
    return results


def sb3_vs_ours(args, train: dict, log: list) -> None:
    """SB3's PPO and our ``paper`` preset, both at SB3's layout (``--sb3-envs`` envs x
    49,152 / envs steps per rollout); skipped with one line where SB3 is missing."""
    import importlib.util

    missing = [
        m for m in ("torch", "stable_baselines3") if not importlib.util.find_spec(m)
    ]
    if missing:
        print(
            f"  SB3: skipped ({', '.join(missing)} not installed; "
            "pip install -e '.[bench]', see docs/benchmarks.md)"
        )
        return
    n = args.sb3_envs
    spec = {"kind": "sb3_ppo", "envs": n, "iterations": args.sb3_iterations}
    train[("today", "paper", "sb3")] = measure(ROOT, spec, log)
    spec = {
        "kind": "train_loop",
        "preset": "paper",
        "envs": n,
        "iterations": args.sb3_iterations,
    }
    train[("today", "paper", "loop_sb3_layout")] = measure(ROOT, spec, log)


def _rate(result: dict | None, key: str) -> float | None:
    return None if result is None else result.get(key)


def table(args, today, side, results, train) -> list[list[str]]:
    """Rows of the results table: what, this checkout, baseline, ratio."""
    rows = [["what", "this checkout", f"baseline {results['baseline'] or '-'}", "x"]]

    def row(what, now, then, unit=""):
        ratio = f"{now / then:.2f}" if now and then else "-"
        fmt = lambda v: "-" if v is None else f"{v:,.0f}{unit}"  # noqa: E731
        rows.append([what, fmt(now), fmt(then), ratio])

    base = side.get("baseline", {})
    for car in args.cars:
        for envs in args.envs if car == args.cars[0] else [args.at]:
            now = _rate(today["env"][(car, envs)], "agent_steps_per_s")
            then = None
            if envs == args.at:
                then = _rate(base.get(("env", car)), "agent_steps_per_s")
            row(f"env agent steps/s, {car}, {envs} envs", now, then)
    n = args.at
    for car in args.cars:
        row(
            f"physics steps/s, {car}, {n} cars",
            _rate(side["today"][("physics", car)], "physics_steps_per_s"),
            _rate(base.get(("physics", car)), "physics_steps_per_s"),
        )
    row(
        f"lidar scans/s, {n} cars",
        _rate(side["today"]["lidar"], "scans_per_s"),
        _rate(base.get("lidar"), "scans_per_s"),
    )
    row(
        f"random-start resets/s, {n} envs (whole batch)",
        _rate(side["today"]["reset"], "resets_per_s"),
        _rate(base.get("reset"), "resets_per_s"),
    )
    for car in args.cars:
        now = side["today"][("env", car)]
        then = base.get(("env", car))
        row(
            f"env state bytes per env, {car}",
            _rate(now, "state_bytes_per_env"),
            _rate(then, "state_bytes_per_env"),
            " B",
        )
        row(
            f"compiled step temporaries per env, {car}",
            _rate(now, "step_temp_bytes_per_env"),
            _rate(then, "step_temp_bytes_per_env"),
            " B",
        )
    for preset in args.presets:
        for part in ("loop", "end_to_end"):
            label = "compiled iteration" if part == "loop" else "end to end"
            row(
                f"training env steps/s, {preset} preset, {label}",
                _rate(train.get(("today", preset, part)), "env_steps_per_s"),
                _rate(train.get(("baseline", preset, part)), "env_steps_per_s"),
            )

    def note(what, value, ratio=""):
        rows.append([what, value, "", ratio])

    brax = _rate(train.get(("today", "paper", "brax")), "env_steps_per_s")
    if brax:
        ours = _rate(train.get(("today", "paper", "loop")), "env_steps_per_s")
        ratio = f"{ours / brax:.2f}" if ours else "-"
        note("brax ppo.train, the paper preset's work, compiled", f"{brax:,.0f}", ratio)
    sb3 = train.get(("today", "paper", "sb3"))
    if sb3:
        sb3_envs = sb3["spec"]["envs"]
        ours = _rate(train.get(("today", "paper", "loop")), "env_steps_per_s")
        same = _rate(
            train.get(("today", "paper", "loop_sb3_layout")), "env_steps_per_s"
        )
        sps = sb3["env_steps_per_s"]
        note(
            f"SB3 PPO (torch {sb3['torch']}, {sb3['torch_threads']} threads), "
            f"the paper preset's work, {sb3_envs} envs (x: ours at {n} envs / SB3)",
            f"{sps:,.0f}",
            f"{ours / sps:.2f}" if ours else "-",
        )
        r, u = sb3["rollout_s_per_iteration"], sb3["update_s_per_iteration"]
        note(f"SB3 PPO seconds per iteration: rollout {r:.1f}, update {u:.1f}", "")
        if same:
            note(
                f"ours, paper preset, {sb3_envs} envs (SB3's layout), compiled "
                "iteration (x: / SB3)",
                f"{same:,.0f}",
                f"{same / sps:.2f}",
            )
    mm = results.get("matmul")
    if mm:
        note(
            f"float32 matmul GFLOP/s, best of n = 512-4096 (n = {mm['best_size']})",
            f"{mm['gflops']:,.1f}",
        )
        for preset in args.presets:
            rate = _rate(train.get(("today", preset, "loop")), "env_steps_per_s")
            flops = results["network_flops"][preset]["flops_per_env_step"]
            if rate:
                gf = rate * flops / 1e9
                note(
                    f"{preset} preset's compiled iteration, network GFLOP/s "
                    "(x: of the matmul reference)",
                    f"{gf:,.1f}",
                    f"{gf / mm['gflops']:.2f}",
                )
        if sb3:
            gf = (
                sb3["env_steps_per_s"]
                * results["network_flops"]["paper"]["flops_per_env_step"]
                / 1e9
            )
            note(
                "SB3 PPO, network GFLOP/s (x: of the matmul reference)",
                f"{gf:,.1f}",
                f"{gf / mm['gflops']:.2f}",
            )
    t = results["torcs"]
    per_core = results["ours_per_core"]["agent_steps_per_s"]
    note(f"ours, one process per core, {n} envs each", f"{per_core:,.0f}")
    if t is not None:
        two = t["agent_steps_per_s_two_processes"]
        note(
            "TORCS agent steps/s, one process",
            f"{t['agent_steps_per_s_one_process']:,.0f}",
        )
        note("TORCS agent steps/s, one process per core", f"{two:,.0f}")
        ours = _rate(today["env"].get(("active", n)), "agent_steps_per_s")
        if ours:
            note(
                f"ours ({n} envs, one process) / TORCS per machine", f"{ours / two:.2f}"
            )
        note("ours (one process per core) / TORCS per machine", f"{per_core / two:.2f}")
    return rows


def markdown(results: dict) -> str:
    m, v = results["machine"], results["versions"]
    lines = [
        "# Throughput benchmark (`python experiments/bench/run.py`)",
        "",
        "Written by the script; do not edit by hand. "
        f"Run of {results['date']} at commit {results['commit']}"
        f"{' (with uncommitted changes)' if results['dirty'] else ''}; "
        f"baseline {results['baseline']} (the commit before the throughput issue).",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['platform']}; load average "
        f"(1, 5, 15 min) {m['load_at_start']} at the start, {m['load_at_end']} at "
        "the end (each measurement's own is in RESULTS.json).",
        "Packages: "
        + ", ".join(f"{k} {val or 'not installed'}" for k, val in v.items())
        + ".",
        f"Protocol: {results['protocol']}.",
        "",
    ]
    rows = results["table"]
    lines.append("| " + " | ".join(rows[0]) + " |")
    lines.append("| --- | ---: | ---: | ---: |")
    lines += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--envs", type=int, nargs="+", default=[1, 64, 512, 2048, 8192])
    p.add_argument("--cars", nargs="+", default=["active", "passive"])
    p.add_argument(
        "--at", type=int, default=2048, help="envs of the side-by-side parts"
    )
    p.add_argument("--steps", type=int, default=20, help="agent steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--baseline", default=BASELINE)
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--no-torcs", action="store_true")
    p.add_argument("--torcs-laps", type=int, default=20)
    p.add_argument("--no-train", action="store_true")
    p.add_argument("--no-brax", action="store_true")
    p.add_argument("--no-matmul", action="store_true")
    p.add_argument("--brax-iterations", type=int, default=6)
    p.add_argument("--no-sb3", action="store_true")
    p.add_argument("--sb3-envs", type=int, default=24, help="SB3's envs (the paper's)")
    p.add_argument("--sb3-iterations", type=int, default=2)
    p.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    p.add_argument(
        "--train-steps",
        nargs="+",
        default=[],
        metavar="PRESET=STEPS",
        help=f"env steps of each end-to-end training run (default {TRAIN_STEPS})",
    )
    p.add_argument(
        "--out",
        default=str(BENCH / "RESULTS"),
        help="results path without suffix (.md and .json are written)",
    )
    args = p.parse_args()
    try:
        args.train_steps = {
            k: int(v) for k, v in (item.split("=", 1) for item in args.train_steps)
        }
    except ValueError:
        p.error("--train-steps expects PRESET=STEPS, e.g. paper=245760")
    if args.worker:
        worker(args.worker)
        return
    if shutil.which("taskset") is None:
        sys.exit("taskset (util-linux) is needed for the per-core measurement")
    results = run_all(args)
    text = markdown(results)
    print()
    print(text)
    out = Path(args.out)
    out.with_suffix(".json").write_text(json.dumps(results, indent=1, allow_nan=False))
    out.with_suffix(".md").write_text(text)
    print(f"written: {out.with_suffix('.md')}, {out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
