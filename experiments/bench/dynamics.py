"""Physics steps per second of ``a4wd_jax.dynamics.step`` for batches of cars.

Prints the machine (CPU model, cores, load average), the package versions and one
table per car (cars, physics steps/s, ns per car-step, CPU ns per car-step). Run:
``python experiments/bench/dynamics.py [--steps 200] [--cars 1 256 2048 8192]``.
Each timing is the best of ``--repeats`` runs of a jitted ``lax.scan`` of ``--steps``
physics steps over ``vmap``-ed cars with random controls, after a warm-up compile.

``--baseline REV`` (e.g. ``6801fbf``, the commit before issue 11) measures the same
in a git worktree of ``REV`` (``/tmp/wt_<REV>``, added if missing) in the same
invocation: ``--rounds`` times in turn, today's code and the baseline, each in its
own process (this script with ``PYTHONPATH`` at the checkout), so that both see the
same machine; the table gives each side's best and the ratio, with the load average
of every round. ``--json PATH`` writes the results.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def make_runner(params, n_cars: int, n_steps: int):
    import jax
    import jax.numpy as jnp

    from a4wd_jax import dynamics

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


def load_average() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


def versions() -> str:
    import jax
    import jaxlib
    import numpy

    return (
        f"python {platform.python_version()}, jax {jax.__version__}, "
        f"jaxlib {jaxlib.__version__}, numpy {numpy.__version__}"
    )


def measure(names, cars_list, n_steps: int, repeats: int) -> dict:
    """{car: {n: (steps/s, cpu ns per car-step)}} of the a4wd_jax on the path."""
    import jax

    from a4wd_jax import cars

    out = {}
    for name in names:
        params = cars.make(name)
        out[name] = {}
        for n in cars_list:
            run, state = make_runner(params, n, n_steps)
            key = jax.random.PRNGKey(0)
            jax.block_until_ready(run(state, key))
            best = cpu = float("inf")
            for _ in range(repeats):
                t0, c0 = time.perf_counter(), time.process_time()
                jax.block_until_ready(run(state, key))
                best = min(best, time.perf_counter() - t0)
                cpu = min(cpu, time.process_time() - c0)
            out[name][n] = (n * n_steps / best, 1e9 * cpu / (n * n_steps))
    return out


def worktree(rev: str) -> Path:
    """A git worktree of ``rev`` under /tmp (added if missing)."""
    path = Path(f"/tmp/wt_{rev}")
    if not (path / "a4wd_jax").exists():
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(path), rev],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
    return path


def measure_in(checkout: Path, args) -> dict:
    """:func:`measure` in a child process importing a4wd_jax from ``checkout``."""
    cmd = [sys.executable, __file__, "--child", "--steps", str(args.steps)]
    cmd += ["--repeats", str(args.repeats), "--car", *args.car]
    cmd += ["--cars", *map(str, args.cars)]
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    done = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    return {c: {int(n): v for n, v in t.items()} for c, t in result.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cars", type=int, nargs="+", default=[1, 256, 2048, 8192])
    parser.add_argument("--car", nargs="+", default=["active", "passive"])
    parser.add_argument("--baseline", metavar="REV", help="e.g. 6801fbf")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", metavar="PATH")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.car, args.cars, args.steps, args.repeats)))
        return

    import jax

    print(f"machine: {cpu_name()}, {os.cpu_count()} CPUs, {jax.devices()[0].platform}")
    print(f"packages: {versions()}")
    print(f"load average at start (1, 5, 15 min): {load_average()}")
    sides = {"today": ROOT}
    if args.baseline:
        sides[args.baseline] = worktree(args.baseline)
    rounds = []
    for i in range(args.rounds if args.baseline else 1):
        for side, checkout in sides.items():
            result = measure_in(checkout, args)
            rounds.append({"round": i, "side": side, "load": load_average(), **result})
            print(f"round {i} {side:>8}: load {rounds[-1]['load']}", flush=True)

    best = {
        side: {
            car: {
                n: max(
                    (r[car][n] for r in rounds if r["side"] == side),
                    key=lambda v: v[0],
                )
                for n in args.cars
            }
            for car in args.car
        }
        for side in sides
    }
    for car in args.car:
        print(f"\n{car} car (best of {len(rounds) // len(sides)} rounds)")
        head = f"{'cars':>6} {'physics steps/s':>16} {'ns/car-step':>12} {'cpu ns':>8}"
        if args.baseline:
            head += f" {args.baseline + ' steps/s':>16} {'cpu ns':>8} {'ratio':>6}"
            head += f" {'cpu ratio':>9}"
        print(head)
        for n in args.cars:
            rate, cpu = best["today"][car][n]
            line = f"{n:>6} {rate:>16,.0f} {1e9 / rate:>12.1f} {cpu:>8.1f}"
            if args.baseline:
                b_rate, b_cpu = best[args.baseline][car][n]
                line += f" {b_rate:>16,.0f} {b_cpu:>8.1f} {rate / b_rate:>6.2f}"
                line += f" {b_cpu / cpu:>9.2f}"
            print(line)
    print(f"\nload average at end (1, 5, 15 min): {load_average()}")
    if args.json:
        record = {
            "machine": cpu_name(),
            "cpus": os.cpu_count(),
            "packages": versions(),
            "args": vars(args),
            "rounds": rounds,
            "best": best,
        }
        Path(args.json).write_text(json.dumps(record, indent=1, default=str))


if __name__ == "__main__":
    main()
