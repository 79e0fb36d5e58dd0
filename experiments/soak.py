"""Soak test of the batched auto-resetting env under random, extreme, policy actions.

``python experiments/soak.py [--steps 10_000_000] [--envs 2048] [--car active]
[--seed 0] [--out runs/soak_active_s0.json]`` runs
``a4wd_jax.wrappers.wrap(make_env(car, start="random"), envs)`` for ``--steps``
agent steps (summed over the batch) in jitted chunks (a ``lax.scan`` of ``--chunk``
steps per call), with the batch split in fixed proportions (``--mix``, default
0.4 / 0.2 / 0.4) into three groups of envs:

* ``uniform``: actions uniform in [-1, 1];
* ``extreme``: uniform actions with each entry replaced, with probability
  ``--extreme-prob``, by one of NaN, +-inf, +-1e30, +-3.4e38, +-1e-40 (a float32
  denormal);
* ``policy``: the committed policy of the car (``experiments/results/cpu_<car>_s0/
  policy.msgpack``, restored with ``a4wd_jax.evaluate.restore`` /
  ``a4wd_jax.checkpoint.load_policy``), its deterministic action plus Gaussian noise of
  standard deviation ``--noise``, clipped to [-1, 1] (uniform noise alone rarely gets
  a car beyond low speed; the policy drives it fast).

Counted on the device, per group: env steps, episodes, each termination reason (the
env's ``term_*`` metrics) and time-limit truncations, env steps with a non-finite value
in the observation, the final observation, the reward, ``done``, the physical state
(``pipeline_state`` without ``lap_time``, NaN until a finish by contract), the
telemetry or the metrics, lap times that are neither NaN nor >= 0, the non-finite
action entries sent against those the env counted (``nonfinite_actions``), the
maximum speed and the fastest finish. Prints a table and the machine (CPU model,
cores, load average, jax version and devices) and writes everything to ``--out`` as
JSON. Exit status 1 when a non-finite value was seen or the env's count of non-finite
actions differs from what was sent, else 0.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax import cars, evaluate, host, ppo, rundir, wrappers
from a4wd_jax import distributions as dist
from a4wd_jax import env as E  # noqa: N812

ROOT = Path(__file__).resolve().parents[1]
GROUPS = ("uniform", "extreme", "policy")
SPECIAL = np.array(
    [np.nan, np.inf, -np.inf, 1e30, -1e30, 3.4e38, -3.4e38, 1e-40, -1e-40],
    dtype=np.float32,
)
REASONS = (*E.TERMINATIONS, "non_finite")
NONFINITE = ("obs", "final_obs", "reward", "done", "state", "telemetry", "metrics")
COUNTERS = (
    "env_steps",
    "episodes",
    *(f"term_{r}" for r in REASONS),
    "truncated",
    *(f"nonfinite_{k}" for k in NONFINITE),
    "bad_lap_time",
    "nonfinite_actions_sent",
    "nonfinite_actions_counted",
)


def machine() -> dict:
    return {
        "cpu": host.cpu_model(),
        "cores": os.cpu_count(),
        "load_average": host.load_average(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "python": platform.python_version(),
    }


def group_sizes(envs: int, mix: list[float]) -> list[int]:
    """Env counts of the groups in the proportions ``mix`` (sum ``envs``)."""
    total = sum(mix)
    sizes = [int(round(envs * m / total)) for m in mix]
    sizes[-1] = envs - sum(sizes[:-1])
    if min(sizes) < 0:
        raise ValueError(f"bad --mix {mix} for {envs} envs")
    return sizes


def load_policy(path: Path):
    """(act, label): ``act(obs [N, 28]) -> [N, A]`` the deterministic action."""
    trainer, params, obs_stats, meta, _ = evaluate.restore(path.parent, str(path))
    config = trainer.config

    def act(obs):
        head, _ = trainer.model.apply(params, ppo.observe(obs_stats, obs, config))
        return dist.mode_action(config.policy_dist, head)

    steps = int(meta.get("env_steps", -1))
    return act, f"{path} ({config.policy_dist}, {steps} env steps)"


def _rows_nonfinite(tree, batch: int) -> jax.Array:
    """[B] True where any floating leaf of the batched tree is non-finite."""
    bad = jnp.zeros(batch, bool)
    for leaf in jax.tree_util.tree_leaves(tree):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            bad = bad | jnp.any(~jnp.isfinite(leaf.reshape(batch, -1)), axis=1)
    return bad


def make_chunk(benv, sizes, act_policy, chunk: int, noise: float, p_extreme: float):
    """The compiled call: ``chunk`` agent steps of the whole batch, with counters."""
    envs = sum(sizes)
    n_act = benv.action_size
    group = np.repeat(np.arange(len(GROUPS)), sizes)
    onehot = jnp.asarray(np.eye(len(GROUPS), dtype=np.float32)[group])  # [B, 3]
    lo_x, lo_p = sizes[0], sizes[0] + sizes[1]
    special = jnp.asarray(SPECIAL)

    def per_group(x):
        """[B] values -> [3] int32 sums per group."""
        return jnp.round(onehot.T @ x.astype(jnp.float32)).astype(jnp.int32)

    def actions(obs, key):
        k_u, k_m, k_s, k_n = jax.random.split(key, 4)
        a = jax.random.uniform(k_u, (envs, n_act), jnp.float32, -1.0, 1.0)
        idx = jnp.arange(envs)[:, None]
        pick = jax.random.bernoulli(k_m, p_extreme, (envs, n_act))
        pick = pick & (idx >= lo_x) & (idx < lo_p)  # the extreme group only
        a = jnp.where(
            pick, special[jax.random.randint(k_s, a.shape, 0, special.size)], a
        )
        if sizes[2]:
            mean = act_policy(obs[lo_p:])
            eps = jax.random.normal(k_n, mean.shape, jnp.float32)
            a = a.at[lo_p:].set(jnp.clip(mean + noise * eps, -1.0, 1.0))
        return a

    def body(carry, _):
        state, key, acc, vmax, best_lap = carry
        key, k_act = jax.random.split(key)
        a = actions(state.obs, k_act)
        nxt = benv.step(state, a)
        m = nxt.metrics
        tel = nxt.info["telemetry"]
        ps = nxt.pipeline_state
        lap = ps.lap_time
        checks = {
            "obs": nxt.obs,
            "final_obs": nxt.info["final_obs"],
            "reward": nxt.reward,
            "done": nxt.done,
            "state": ps.replace(lap_time=jnp.zeros_like(lap)),
            "telemetry": {k: v for k, v in tel.items() if k != "lap_time"},
            "metrics": (m, nxt.info["episode_metrics"]),
        }
        done = nxt.done > 0
        rows = {
            "env_steps": jnp.ones(envs),
            "episodes": done,
            **{f"term_{r}": m[f"term_{r}"] for r in REASONS},
            "truncated": nxt.info["truncation"],
            **{f"nonfinite_{k}": _rows_nonfinite(v, envs) for k, v in checks.items()},
            "bad_lap_time": ~(jnp.isnan(lap) | (lap >= 0.0))
            | ~(jnp.isnan(tel["lap_time"]) | (tel["lap_time"] >= 0.0)),
            "nonfinite_actions_sent": jnp.sum(~jnp.isfinite(a), axis=1),
            "nonfinite_actions_counted": m["nonfinite_actions"],
        }
        acc = {k: acc[k] + per_group(v) for k, v in rows.items()}
        speed = jnp.where(jnp.isfinite(tel["speed"]), tel["speed"], 0.0)
        vmax = jnp.maximum(vmax, jnp.max(jnp.where(onehot > 0, speed[:, None], 0), 0))
        finish = (m["term_finish"] > 0) & jnp.isfinite(tel["lap_time"])
        lap_f = jnp.where(finish, tel["lap_time"], jnp.inf)
        best_lap = jnp.minimum(
            best_lap, jnp.min(jnp.where(onehot > 0, lap_f[:, None], jnp.inf), 0)
        )
        return (nxt, key, acc, vmax, best_lap), None

    def run(state, key):
        acc = {k: jnp.zeros(len(GROUPS), jnp.int32) for k in COUNTERS}
        vmax = jnp.zeros(len(GROUPS), jnp.float32)
        best = jnp.full(len(GROUPS), jnp.inf, jnp.float32)
        (state, key, acc, vmax, best), _ = jax.lax.scan(
            body, (state, key, acc, vmax, best), None, length=chunk
        )
        return state, key, acc, vmax, best

    return jax.jit(run, donate_argnums=0)


def table(counts: dict, vmax, best, sizes) -> str:
    cols = [*GROUPS, "total"]
    head = f"{'':28s}" + "".join(f"{c:>14s}" for c in cols)
    lines = [
        head,
        f"{'envs':28s}" + "".join(f"{n:>14,d}" for n in [*sizes, sum(sizes)]),
    ]
    for key in COUNTERS:
        vals = [*counts[key], sum(counts[key])]
        lines.append(f"{key:28s}" + "".join(f"{v:>14,d}" for v in vals))
    speeds = [*vmax, max(vmax)]
    lines.append(f"{'max speed [m/s]':28s}" + "".join(f"{v:>14.1f}" for v in speeds))
    laps = [*best, min(best)]
    lines.append(
        f"{'fastest finish [s]':28s}"
        + "".join(f"{v:>14.2f}" if math.isfinite(v) else f"{'-':>14s}" for v in laps)
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=10_000_000, help="agent steps, total")
    p.add_argument("--envs", type=int, default=2048)
    p.add_argument("--car", choices=cars.KINDS, default="active")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--out", type=Path, help="JSON path (default runs/soak_<car>_s<seed>.json)"
    )
    p.add_argument("--chunk", type=int, default=50, help="agent steps per call")
    p.add_argument(
        "--mix",
        type=float,
        nargs=3,
        default=[0.4, 0.2, 0.4],
        metavar=("UNIFORM", "EXTREME", "POLICY"),
        help="proportions of the batch per group",
    )
    p.add_argument("--noise", type=float, default=0.3, help="policy noise std")
    p.add_argument("--extreme-prob", type=float, default=0.3)
    p.add_argument("--policy", type=Path, help="policy .msgpack (default committed)")
    args = p.parse_args(argv)
    if args.steps < 1 or args.envs < 1 or args.chunk < 1:
        p.error("--steps, --envs and --chunk must be >= 1")
    if min(args.mix) < 0 or sum(args.mix) <= 0:
        p.error("--mix takes three proportions >= 0, not all 0")
    out = args.out or ROOT / "runs" / f"soak_{args.car}_s{args.seed}.json"
    policy = args.policy or (
        ROOT / "experiments" / "results" / f"cpu_{args.car}_s0" / rundir.LATEST_POLICY
    )

    sizes = group_sizes(args.envs, args.mix)
    info = machine()
    print(
        f"machine: {info['cpu']}, {info['cores']} cores, load {info['load_average']}, "
        f"jax {info['jax']} on {info['backend']} {info['devices']}"
    )
    act, policy_label = load_policy(policy)
    print(f"policy: {policy_label}")
    env = E.make_env(args.car, start="random")
    benv = wrappers.wrap(env, args.envs)
    run = make_chunk(benv, sizes, act, args.chunk, args.noise, args.extreme_prob)
    per_call = args.envs * args.chunk
    calls = math.ceil(args.steps / per_call)
    print(
        f"{args.car} car, {args.envs} envs ({dict(zip(GROUPS, sizes, strict=True))}), "
        f"{calls} calls x {args.chunk} steps = {calls * per_call:,d} agent steps"
    )

    key = jax.random.PRNGKey(args.seed)
    k_reset, key = jax.random.split(key)
    state = jax.jit(benv.reset)(k_reset)
    t0 = time.perf_counter()
    compiled = run.lower(state, key).compile()
    compile_s = time.perf_counter() - t0

    counts = {k: [0] * len(GROUPS) for k in COUNTERS}
    vmax = [0.0] * len(GROUPS)
    best = [math.inf] * len(GROUPS)
    t0 = last = time.perf_counter()
    for i in range(calls):
        state, key, acc, v, b = compiled(state, key)
        acc, v, b = jax.device_get((acc, v, b))
        for k in COUNTERS:
            counts[k] = [c + int(x) for c, x in zip(counts[k], acc[k], strict=True)]
        vmax = [max(x, float(y)) for x, y in zip(vmax, v, strict=True)]
        best = [min(x, float(y)) for x, y in zip(best, b, strict=True)]
        now = time.perf_counter()
        if now - last > 30 or i == calls - 1:
            so_far = (i + 1) * per_call
            print(
                f"  {so_far:>13,d} steps, {so_far / (now - t0):,.0f} steps/s, "
                f"non-finite {sum(sum(counts[f'nonfinite_{k}']) for k in NONFINITE)}",
                flush=True,
            )
            last = now
    run_s = time.perf_counter() - t0
    steps = calls * per_call

    nonfinite = sum(sum(counts[f"nonfinite_{k}"]) for k in NONFINITE)
    bad = nonfinite + sum(counts["bad_lap_time"])
    mismatch = counts["nonfinite_actions_sent"] != counts["nonfinite_actions_counted"]
    ok = bad == 0 and not mismatch
    print()
    print(table(counts, vmax, best, sizes))
    print()
    print(
        f"{steps:,d} agent steps in {run_s:.1f} s: {steps / run_s:,.0f} agent steps/s "
        f"({steps * env.config.substeps / run_s:,.0f} physics steps/s); "
        f"compile {compile_s:.1f} s"
    )
    info_end = machine()
    print(f"load average at the end: {info_end['load_average']}")
    if sum(counts["term_non_finite"]):
        print(f"WARNING: {sum(counts['term_non_finite'])} non-finite physics states")
    print("OK" if ok else "FAILED: non-finite values or miscounted actions")

    record = {
        "args": {
            k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()
        },
        "policy": policy_label,
        "machine": info,
        "load_average_end": info_end["load_average"],
        "groups": dict(zip(GROUPS, sizes, strict=True)),
        "agent_steps": steps,
        "run_seconds": run_s,
        "compile_seconds": compile_s,
        "agent_steps_per_second": steps / run_s,
        "counts": {k: dict(zip(GROUPS, v, strict=True)) for k, v in counts.items()},
        "max_speed": dict(zip(GROUPS, vmax, strict=True)),
        "fastest_finish": {
            g: (b if math.isfinite(b) else None)
            for g, b in zip(GROUPS, best, strict=True)
        },
        "ok": ok,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2, allow_nan=False) + "\n")
    print(f"wrote {out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
