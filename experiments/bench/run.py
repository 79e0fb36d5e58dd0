"""Throughput under a fixed protocol: this checkout, its predecessors, TORCS, brax, SB3.

``python experiments/bench/run.py`` runs the protocol of ``experiments/bench/README.md``
on this machine and writes ``experiments/bench/RESULTS.md`` and ``RESULTS.json`` (every
measurement with its load averages, the machine, the package versions, and the
history of earlier runs, each tagged with the machine it ran on). Every measurement
runs in a fresh process (``bench_measures.py``) with ``PYTHONPATH`` at the checkout
being measured: this one, ``--baseline`` (the commit before the throughput issue) or
``--reference`` (the commit before the compile-time work of issue 24), each checked
out as a git worktree. What meets or misses a target is measured ``--repeats`` times,
alternating the contenders within each repeat, and reported as min / median / max;
a target counts as met on the median only. ``--only KIND [--set key=value ...]`` runs
one measurement in this process and prints it (no files written).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from a4wd_jax import host  # the machine's name and load, as every record gives them

ROOT = Path(__file__).resolve().parents[2]
BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
import bench_measures as bm  # noqa: E402  experiments/bench/bench_measures.py
import bench_torcs  # noqa: E402  experiments/bench/bench_torcs.py

BASELINE = "6801fbf"  # the last commit before the throughput issue
REFERENCE = "44e409f"  # the last commit before issue 24's compile-time work
# Env steps of the end-to-end training runs (the cpu preset: 16 iterations at 2048
# envs, two evaluations included).
E2E_STEPS = 1_048_576
# Consecutive compiled iterations averaged per preset (paper: ~40 s each here).
LOOP_ITERATIONS = {"cpu": 8, "paper": 2}
# The compile and end-to-end targets (issue 24) are the `cpu` preset's as it was when
# they were set: its 128-128 network (+128), the preset's until the levers stage of
# issue 22 widened it. Both contenders (today and the reference commit) get it, so
# that the ratio compares the same programs' work.
CPU_TARGET_NETWORK = {"trunk": [128, 128], "value_layers": [128]}
# The targets: (name, what is divided by what, the bound on the median ratio).
TARGETS = {
    "env_vs_torcs": (
        "env (standing starts, steady state, one process, 2048 envs) / TORCS per "
        "machine (start-up removed)",
        4.0,
    ),
    "compile": ("compile time of the cpu preset's programs: reference / this", 2.0),
    "end_to_end": ("a 1 M-step cpu run end to end: this / reference", 1.5),
    "lidar": ("lidar scans/s at 2048 cars: this / baseline", 5.0),
}


# -- statistics (pure; tests/test_bench.py) --------------------------------------------


def spread(values) -> dict:
    """min / median / max of a list of numbers (with the values and their count)."""
    v = [float(x) for x in values]
    if not v:
        raise ValueError("no values")
    return {
        "min": min(v),
        "median": statistics.median(v),
        "max": max(v),
        "n": len(v),
        "values": v,
    }


def paired_ratios(numerators, denominators) -> dict:
    """`spread` of the ratios of values measured side by side in one repeat each."""
    if len(numerators) != len(denominators):
        raise ValueError(
            f"{len(numerators)} numerators, {len(denominators)} denominators"
        )
    return spread(a / b for a, b in zip(numerators, denominators, strict=True))


def verdict(ratio: dict, bound: float) -> str:
    """'met' when the median ratio reaches the bound, else 'missed'; a target needs
    at least 3 repeats."""
    if ratio["n"] < 3:
        return "too few repeats"
    return "met" if ratio["median"] >= bound else "missed"


def shared_clock_rate(results: list[dict], envs: int, steps: int) -> float:
    """Agent steps/s of processes that ran at once: their summed steps over one wall
    clock, from the first one's start to the last one's end."""
    start = min(r["wall_start"] for r in results)
    end = max(r["wall_end"] for r in results)
    return len(results) * envs * steps / (end - start)


# -- processes -------------------------------------------------------------------------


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


def worktree(commit: str) -> Path:
    """A detached worktree of ``commit`` in the temp folder (made once, reused)."""
    folder = Path(tempfile.gettempdir()) / f"a4wd_bench_{commit}"
    if (folder / ".git").exists():
        if git("rev-parse", "HEAD", cwd=folder) == git("rev-parse", commit):
            return folder
        subprocess.run(["git", "worktree", "remove", "--force", str(folder)], cwd=ROOT)
    git("worktree", "add", "--detach", str(folder), commit)
    return folder


def _cold_env(root: Path, pin: int | None = None) -> dict:
    """A fresh process's environment: ``root``'s package, no compilation cache (a
    cold start, as on a fresh machine: neither JAX's variable nor the CLI's own
    cache, ``a4wd_jax.xla_cache``), one XLA thread when pinned to a core."""
    env = dict(os.environ, PYTHONPATH=str(root), A4WD_JAX_CACHE="off")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    if pin is not None:
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "")
            + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        ).strip()
    return env


def spawn(root: Path, spec: dict, pin: int | None = None) -> subprocess.Popen:
    """Start one measurement (``bench_measures.MEASURES[spec["kind"]]``) of the
    package in ``root`` in a fresh process."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)]
    if pin is not None:
        cmd = ["taskset", "-c", str(pin), *cmd]
    return subprocess.Popen(
        cmd,
        cwd=root,
        env=_cold_env(root, pin),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def collect(proc: subprocess.Popen, timeout: float = 1800) -> dict:
    out, err = proc.communicate(timeout=timeout)
    for line in out.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    raise RuntimeError(f"measurement failed (exit {proc.returncode}):\n{err[-2000:]}")


class Log:
    """Every measurement of one run, each with its spec, load averages and wall time."""

    def __init__(self):
        self.entries: list[dict] = []

    def add(self, label: str, spec: dict, before: list, t0: float, result: dict):
        result.update(
            label=label, spec=spec, load_before=before, load_after=host.load_average()
        )
        result["wall_s"] = round(time.perf_counter() - t0, 1)
        self.entries.append(result)
        print(f"  {label} {json.dumps(spec)}: {_brief(result)}", flush=True)
        return result

    def measure(self, label: str, root: Path, spec: dict) -> dict:
        before, t0 = host.load_average(), time.perf_counter()
        return self.add(label, spec, before, t0, collect(spawn(root, spec)))


def _brief(result: dict) -> str:
    keys = ("agent_steps_per_s", "physics_steps_per_s", "scans_per_s", "resets_per_s")
    for key in (*keys, "env_steps_per_s", "total_s", "gflops"):
        if key in result:
            return f"{result[key]:,.1f} {key}"
    return ", ".join(f"{k} {v:,.0f}" for k, v in result.items() if "per_s" in k)


def per_core(log: Log, root: Path, spec: dict, cores: int) -> dict:
    """``env_per_core`` in one process per core, started on one shared clock: every
    process compiles and warms up, then all are told GO at once."""
    before, t0 = host.load_average(), time.perf_counter()
    procs = [spawn(root, spec, pin=i) for i in range(cores)]
    for p in procs:  # wait for every warm-up
        for line in p.stdout:
            if line.strip() == "READY":
                break
        else:
            raise RuntimeError(f"a per-core process ended early:\n{p.stderr.read()}")
    for p in procs:
        p.stdin.write("GO\n")
        p.stdin.flush()
    each = [collect(p) for p in procs]
    rate = shared_clock_rate(each, spec["envs"], spec["steps"])
    result = {"agent_steps_per_s": rate, "processes": cores, "each": each}
    return log.add("per_core", spec, before, t0, result)


def train_end_to_end(log: Log, label: str, root: Path, preset: str, envs: int) -> dict:
    """Wall time of ``python -m a4wd_jax.train`` for `E2E_STEPS` env steps, cold."""
    spec = {"kind": "train_end_to_end", "preset": preset, "envs": envs}
    spec["overrides"] = CPU_TARGET_NETWORK
    before, t0 = host.load_average(), time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "a4wd_jax.train", "--preset", preset]
        cmd += ["--envs", str(envs), "--total-steps", str(E2E_STEPS), "--out", str(out)]
        cmd += ["--eval-every", str(E2E_STEPS // 2), "--no-progress"]
        for field, value in CPU_TARGET_NETWORK.items():
            cmd += ["--set", f"{field}={json.dumps(value)}"]
        t1 = time.perf_counter()
        proc = subprocess.run(
            cmd, cwd=root, env=_cold_env(root), capture_output=True, text=True
        )
        wall = time.perf_counter() - t1
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
        done = _env_steps_done(out) or E2E_STEPS
    result = {"env_steps": done, "run_s": wall, "env_steps_per_s": done / wall}
    return log.add(label, spec, before, t0, result)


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


def torcs_repeat(log: Log, args) -> dict | None:
    if bench_torcs.binary() is None:
        return None
    before, t0 = host.load_average(), time.perf_counter()
    result = bench_torcs.rates(1, args.torcs_laps, args.cores)
    for key in ("one_process", "per_machine"):
        result[f"agent_steps_per_s_{key}"] = (
            result[f"physics_steps_per_s_{key}"] / bm.SUBSTEPS
        )
    return log.add(
        "torcs", {"kind": "torcs", "laps": args.torcs_laps}, before, t0, result
    )


# -- the protocol ----------------------------------------------------------------------


def env_spec(args, car="active", envs=None, start="standing") -> dict:
    return {
        "kind": "env_steady",
        "car": car,
        "envs": envs or args.at,
        "start": start,
        "warmup": args.warmup,
        "steps": args.steps,
    }


def repeat(log: Log, args, roots: dict, r: int) -> dict:
    """One repeat of everything a target rests on, the contenders alternating (their
    order reversed on odd repeats, so that neither always runs first)."""

    def pair(label, spec, a="today", b="reference"):
        order = (a, b) if r % 2 == 0 else (b, a)
        got = {
            k: log.measure(f"{label} {k}", roots[k], spec) for k in order if k in roots
        }
        return got.get(a), got.get(b)

    out: dict = {}
    if r % 2:  # TORCS and the env row, back to back, in turns
        out["torcs"] = None if args.no_torcs else torcs_repeat(log, args)
    out["env_standing"] = log.measure("env standing", ROOT, env_spec(args))
    if not r % 2:
        out["torcs"] = None if args.no_torcs else torcs_repeat(log, args)
    out["env_random"] = log.measure("env random", ROOT, env_spec(args, start="random"))
    spec = dict(env_spec(args), kind="env_per_core")
    out["per_core"] = per_core(log, ROOT, spec, args.cores)
    lid = {"kind": "lidar", "envs": args.at, "repeats": 5}
    out["lidar"], out["lidar_baseline"] = pair("lidar", lid, b="baseline")
    if not args.no_train:
        spec = {"kind": "compile_times", "preset": "cpu", "envs": args.at}
        spec["overrides"] = CPU_TARGET_NETWORK
        out["compile"], out["compile_reference"] = pair("compile", spec)
        order = ("today", "reference") if r % 2 == 0 else ("reference", "today")
        for k in order:
            if k in roots:
                name = "e2e" if k == "today" else "e2e_reference"
                out[name] = train_end_to_end(log, f"e2e {k}", roots[k], "cpu", args.at)
    return out


def once(log: Log, args, roots: dict) -> dict:
    """What no target rests on: one measurement each."""
    out: dict = {"env_envs": {}}
    for envs in args.envs:
        out["env_envs"][envs] = log.measure("env", ROOT, env_spec(args, envs=envs))
    out["env_passive"] = log.measure("env passive", ROOT, env_spec(args, car="passive"))
    for k in ("today", "baseline"):
        if k not in roots:
            continue
        spec = env_spec(args, start="random")
        out[f"env_random_{k}"] = log.measure(f"env random {k}", roots[k], spec)
        for car in ("active", "passive"):
            spec = {"kind": "physics", "car": car, "envs": args.at, "steps": 4}
            out[f"physics_{car}_{k}"] = log.measure(
                "physics", roots[k], spec | {"repeats": 3}
            )
        spec = {"kind": "reset", "envs": args.at, "repeats": 3}
        out[f"reset_{k}"] = log.measure("reset", roots[k], spec)
    if not args.no_train:
        for preset in ("cpu", "paper"):
            spec = {"kind": "train_loop", "preset": preset, "envs": args.at}
            spec["iterations"] = LOOP_ITERATIONS[preset]
            out[f"loop_{preset}"] = log.measure("loop", ROOT, spec)
        if not args.no_brax:
            spec = {
                "kind": "brax_ppo",
                "envs": args.at,
                "iterations": args.brax_iterations,
            }
            out["brax"] = log.measure("brax", ROOT, spec)
        if not args.no_sb3 and _has_sb3():
            spec = {"kind": "sb3_ppo", "envs": args.sb3_envs, "iterations": 2}
            out["sb3"] = log.measure("sb3", ROOT, spec)
            spec = {"kind": "train_loop", "preset": "paper", "envs": args.sb3_envs}
            out["loop_paper_sb3_layout"] = log.measure(
                "loop", ROOT, spec | {"iterations": 2}
            )
    spec = {"kind": "matmul", "sizes": [512, 1024, 2048, 4096], "repeats": 3}
    out["matmul"] = log.measure("matmul", ROOT, spec)
    return out


def _has_sb3() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) for m in ("torch", "stable_baselines3"))


def targets(reps: list[dict]) -> dict:
    """Each target's paired ratios over the repeats, and whether it is met."""

    def series(name, key):
        return [rep[name][key] for rep in reps if rep.get(name)]

    out = {}

    def add(name, num, den):
        if num and den and len(num) == len(den):
            ratio = paired_ratios(num, den)
            what, bound = TARGETS[name]
            out[name] = {"what": what, "bound": bound, **ratio}
            out[name]["verdict"] = verdict(ratio, bound)

    torcs = series("torcs", "agent_steps_per_s_per_machine")
    add("env_vs_torcs", series("env_standing", "agent_steps_per_s"), torcs)
    add("compile", series("compile_reference", "total_s"), series("compile", "total_s"))
    add(
        "end_to_end",
        series("e2e", "env_steps_per_s"),
        series("e2e_reference", "env_steps_per_s"),
    )
    add(
        "lidar", series("lidar", "scans_per_s"), series("lidar_baseline", "scans_per_s")
    )
    return out


def repeated_rows(reps: list[dict], at: int = 2048) -> list[list[str]]:
    """Rows of the repeated measurements: what, min, median, max (n repeats)."""

    def series(name, key):
        return [rep[name][key] for rep in reps if rep.get(name)]

    rows = []

    def row(what, values, fmt="{:,.0f}"):
        if values:
            s = spread(values)
            rows.append(
                [
                    what,
                    *(fmt.format(s[k]) for k in ("min", "median", "max")),
                    str(s["n"]),
                ]
            )

    row(
        f"env agent steps/s, active, {at} envs, standing starts",
        series("env_standing", "agent_steps_per_s"),
    )
    row(
        f"env agent steps/s, active, {at} envs, random starts",
        series("env_random", "agent_steps_per_s"),
    )
    row(
        "env agent steps/s, one process per core (shared clock)",
        series("per_core", "agent_steps_per_s"),
    )
    row(
        "TORCS agent steps/s, one process",
        series("torcs", "agent_steps_per_s_one_process"),
    )
    row(
        "TORCS agent steps/s, one process per core",
        series("torcs", "agent_steps_per_s_per_machine"),
    )
    if reps and reps[0].get("torcs"):
        for key, label in (
            ("per_core", "ours per core / TORCS per machine"),
            ("env_random", "ours random starts (one process) / TORCS per machine"),
        ):
            row(
                label,
                [
                    rep[key]["agent_steps_per_s"]
                    / rep["torcs"]["agent_steps_per_s_per_machine"]
                    for rep in reps
                ],
                "{:.2f}",
            )
    row(f"lidar scans/s, {at} cars", series("lidar", "scans_per_s"))
    row(
        f"lidar scans/s, {at} cars, baseline {BASELINE}",
        series("lidar_baseline", "scans_per_s"),
    )
    row(
        "compile s, cpu preset, wall (build + all programs)",
        series("compile", "total_s"),
        "{:.1f}",
    )
    row(
        f"compile s, cpu preset, reference {REFERENCE}",
        series("compile_reference", "total_s"),
        "{:.1f}",
    )
    row(
        "compile s, cpu preset, the programs' own seconds summed (they overlap here)",
        series("compile", "sum_s"),
        "{:.1f}",
    )
    for part in ("init", "iteration", "eval"):
        vals = [
            rep["compile"][part]["trace_lower_s"] + rep["compile"][part]["compile_s"]
            for rep in reps
            if rep.get("compile")
        ]
        row(f"compile s, cpu preset, {part} program", vals, "{:.1f}")
        vals = [
            rep["compile_reference"][part]["trace_lower_s"]
            + rep["compile_reference"][part]["compile_s"]
            for rep in reps
            if rep.get("compile_reference")
        ]
        row(f"compile s, cpu preset, {part} program, reference", vals, "{:.1f}")
    row("1 M-step cpu run end to end, env steps/s", series("e2e", "env_steps_per_s"))
    row(
        f"1 M-step cpu run end to end, env steps/s, reference {REFERENCE}",
        series("e2e_reference", "env_steps_per_s"),
    )
    return rows


def once_rows(one: dict, at: int) -> list[list[str]]:
    """Rows of the single measurements: what, this checkout, baseline, x (no target
    rests on them: one sample each)."""
    rows = []

    def row(what, now, then=None, fmt="{:,.0f}"):
        ratio = f"{now / then:.2f}" if now and then else ""
        cells = [fmt.format(v) if v is not None else "" for v in (now, then)]
        rows.append([what, *cells, ratio])

    def get(name, key):
        return (one.get(name) or {}).get(key)

    for envs, res in sorted(one["env_envs"].items()):
        row(
            f"env agent steps/s, active, {envs} envs, standing",
            res["agent_steps_per_s"],
        )
    row(
        f"env agent steps/s, passive, {at} envs, standing",
        get("env_passive", "agent_steps_per_s"),
    )
    row(
        f"env agent steps/s, active, {at} envs, random starts (x: / baseline)",
        get("env_random_today", "agent_steps_per_s"),
        get("env_random_baseline", "agent_steps_per_s"),
    )
    for car in ("active", "passive"):
        row(
            f"physics steps/s, {car}, {at} cars",
            get(f"physics_{car}_today", "physics_steps_per_s"),
            get(f"physics_{car}_baseline", "physics_steps_per_s"),
        )
    row(
        f"random-start resets/s, {at} envs (whole batch)",
        get("reset_today", "resets_per_s"),
        get("reset_baseline", "resets_per_s"),
    )
    for car, name in (("active", "env_standing_once"), ("passive", "env_passive")):
        res = one.get(name) or {}
        row(f"env state bytes per env, {car}", res.get("state_bytes_per_env"))
        row(
            f"compiled step temporaries per env [B], {car}",
            res.get("step_temp_bytes_per_env"),
        )
    for preset in ("cpu", "paper"):
        row(
            f"training env steps/s, {preset} preset, compiled iteration",
            get(f"loop_{preset}", "env_steps_per_s"),
        )
    return rows


def peer_rows(one: dict) -> list[list[str]]:
    """brax, SB3 and the matmul reference against ours: raw rates and per FLOP."""
    rows = []
    ours_envs = (one.get("loop_paper") or {}).get("spec", {}).get("envs")
    ours = (one.get("loop_paper") or {}).get("env_steps_per_s")
    ours_f = bm.network_flops("paper")["flops_per_env_step"]
    brax = one.get("brax")
    if brax and ours:
        brax_f = bm.brax_flops()["flops_per_env_step"]
        rows.append(
            [
                f"brax ppo.train, the paper preset's work, standing starts, policy "
                f"{brax['policy_hidden']} + value {brax['value_hidden']}",
                f"{brax['env_steps_per_s']:,.0f}",
                f"ours / brax {ours / brax['env_steps_per_s']:.2f}",
                f"per FLOP {ours * ours_f / (brax['env_steps_per_s'] * brax_f):.2f}"
                f" (brax {brax_f / ours_f:.2f} x our FLOPs per env step)",
            ]
        )
    sb3 = one.get("sb3")
    if sb3 and ours:
        same = (one.get("loop_paper_sb3_layout") or {}).get("env_steps_per_s")
        sps = sb3["env_steps_per_s"]
        rows.append(
            [
                f"SB3 PPO (torch {sb3['torch']}, {sb3['torch_threads']} threads), "
                f"the paper preset's work, {sb3['spec']['envs']} envs; per iteration: "
                f"rollout "
                f"{sb3['rollout_s_per_iteration']:.1f} s, "
                f"update {sb3['update_s_per_iteration']:.1f} s",
                f"{sps:,.0f}",
                f"ours ({ours_envs} envs) / SB3 {ours / sps:.2f}",
                f"ours at SB3's layout / SB3 {same / sps:.2f}" if same else "",
            ]
        )
    mm = one.get("matmul")
    if mm:
        rows.append(
            [
                f"float32 matmul GFLOP/s, best of n = 512-4096 (n = {mm['best_size']})",
                f"{mm['gflops']:,.1f}",
                "",
                "",
            ]
        )
        for preset in ("cpu", "paper"):
            rate = (one.get(f"loop_{preset}") or {}).get("env_steps_per_s")
            if rate:
                gf = rate * bm.network_flops(preset)["flops_per_env_step"] / 1e9
                rows.append(
                    [
                        f"{preset} preset's compiled iteration, network GFLOP/s",
                        f"{gf:,.1f}",
                        f"of the matmul reference {gf / mm['gflops']:.2f}",
                        "",
                    ]
                )
    return rows


# -- results files ---------------------------------------------------------------------


def history_entry(results: dict) -> dict:
    """The run's line of the history: its machine, commit and headline medians."""
    t = results["targets"]
    return {
        "date": results["date"],
        "commit": results["commit"],
        "machine": results["machine"],
        "protocol": results["protocol_version"],
        "medians": {k: v["median"] for k, v in t.items()},
    }


def history_rows(history: list[dict]) -> list[list[str]]:
    """One row per run, with its machine; ratios are only ever within a row."""
    rows = []
    for h in history:
        m = h["machine"]
        cells = [
            h["date"],
            h["commit"],
            f"{host.cpu_label(m)}, {m['cores']} cores, {m['platform']}",
            str(h.get("protocol", "-")),
        ]
        med = h.get("medians", {})
        cells += [f"{med[k]:.2f}" if k in med else "-" for k in TARGETS]
        rows.append(cells)
    return rows


def same_machine(a: dict, b: dict) -> bool:
    """Two runs may be compared only on the same CPU model and generation
    (`host.cpu_id`), core count and platform."""
    keys = ("cpu", "cpu_id", "cores", "platform")
    return all(a.get(k) == b.get(k) for k in keys)


def _table(head: list[str], rows: list[list[str]], align: str) -> list[str]:
    """A markdown table; ``align`` has one letter per column: l(eft) or r(ight)."""
    rule = ["---:" if a == "r" else "---" for a in align]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join(rule) + " |"]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def markdown(results: dict) -> str:
    m, v = results["machine"], results["versions"]
    lines = [
        "# Throughput benchmark (`python experiments/bench/run.py`)",
        "",
        "Written by the script; do not edit by hand. The protocol is "
        "[README.md](README.md)'s (version "
        f"{results['protocol_version']}). Run of {results['date']} at commit "
        f"{results['commit']}{' (uncommitted changes)' if results['dirty'] else ''}"
        f"; baseline {results['baseline']}, reference {results['reference']}; "
        f"{results['repeats']} repeats.",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['platform']}; load average "
        f"(1, 5, 15 min) {m['load_at_start']} at the start, {m['load_at_end']} at "
        "the end (each measurement's own is in RESULTS.json).",
        "Packages: "
        + ", ".join(f"{k} {x or 'not installed'}" for k, x in v.items())
        + ".",
        "",
        "## Targets (median of paired ratios, one per repeat)",
        "",
    ]
    rows = [
        [
            t["what"],
            f"{t['min']:.2f}",
            f"{t['median']:.2f}",
            f"{t['max']:.2f}",
            f">= {t['bound']:g}",
            t["verdict"],
        ]
        for t in results["targets"].values()
    ]
    lines += _table(["target", "min", "median", "max", "bound", ""], rows, "lrrrrl")
    lines += ["", "## Repeated measurements", ""]
    lines += _table(
        ["what", "min", "median", "max", "n"], results["repeated_rows"], "lrrrr"
    )
    lines += ["", "## Single measurements (no target rests on them)", ""]
    lines += _table(
        ["what", "this checkout", f"baseline {results['baseline']}", "x"],
        results["once_rows"],
        "lrrr",
    )
    if results["peer_rows"]:
        lines += ["", "## Peers and the machine's reference (single measurements)", ""]
        lines += _table(
            ["what", "env steps/s or GFLOP/s", "ratio", "ratio"],
            results["peer_rows"],
            "lrrr",
        )
    lines += [
        "",
        "## History (each run on its own machine; never divide across rows)",
        "",
        "The medians of each run's target ratios; protocol 1's are single samples "
        "of its own definitions (TORCS with its start-up, random starts, best of 3 "
        "calls of 20 steps), not comparable with protocol 2's.",
        "",
    ]
    head = ["date", "commit", "machine", "protocol", *TARGETS]
    lines += _table(head, history_rows(results["history"]), "llll" + "r" * len(TARGETS))
    return "\n".join(lines) + "\n"


def previous_history(path: Path) -> list[dict]:
    """The history of the previous RESULTS.json (empty where there is none). A
    file of protocol 1 (no history of its own) becomes one line: its machine and
    its own ratios, which protocol 1 defined differently (TORCS with start-up,
    one sample each)."""
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    if "history" in old:
        return list(old["history"])
    rows = {r[0]: r for r in old.get("table", [])}
    medians = {}
    env = rows.get("ours (2048 envs, one process) / TORCS per machine")
    lidar = rows.get("lidar scans/s, 2048 cars")
    if env:
        medians["env_vs_torcs"] = float(env[1])
    if lidar and lidar[3] != "-":
        medians["lidar"] = float(lidar[3])
    keys = ("cpu", "cores", "platform")
    return [
        {
            "date": old.get("date", "?"),
            "commit": old.get("commit", "?"),
            "machine": {k: old.get("machine", {}).get(k) for k in keys},
            "protocol": 1,
            "medians": medians,
        }
    ]


# -- main ------------------------------------------------------------------------------

PROTOCOL_VERSION = 2  # 1: the throughput issue's (random starts, 20-step best-of-3)


def run_all(args) -> dict:
    results: dict = {
        "machine": dict(host.describe(), load_at_start=host.load_average()),
        "versions": versions(),
        "commit": git("rev-parse", "--short", "HEAD"),
        "dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
        "baseline": None,
        "reference": None,
        "protocol_version": PROTOCOL_VERSION,
        "repeats": args.repeats,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }
    log = Log()
    roots = {"today": ROOT}
    if not args.no_baseline:
        roots["baseline"] = worktree(args.baseline)
        results["baseline"] = git("rev-parse", "--short", args.baseline)
        roots["reference"] = worktree(args.reference)
        results["reference"] = git("rev-parse", "--short", args.reference)
    reps = []
    for r in range(args.repeats):
        print(f"repeat {r + 1} of {args.repeats}", flush=True)
        reps.append(repeat(log, args, roots, r))
    print("single measurements", flush=True)
    one = once(log, args, roots)
    one["env_standing_once"] = reps[0]["env_standing"]
    results["machine"]["load_at_end"] = host.load_average()
    results["targets"] = targets(reps)
    results["repeated_rows"] = repeated_rows(reps, args.at)
    results["once_rows"] = once_rows(one, args.at)
    results["peer_rows"] = peer_rows(one)
    results["log"] = log.entries
    return results


def worker(spec: str) -> None:
    """Run one measurement (a JSON {"kind": ..., **kwargs}) and print its JSON."""
    import jax

    import a4wd_jax

    kw = json.loads(spec)
    out = bm.MEASURES[kw.pop("kind")](**kw)
    out["package"] = str(Path(a4wd_jax.__file__).resolve().parent)
    out["devices"] = [str(d) for d in jax.devices()]
    print("RESULT " + json.dumps(out), flush=True)


def _parse_sets(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects key=value, got {item!r}")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument(
        "--only", choices=sorted(bm.MEASURES), help="run one measurement here"
    )
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="--only's arguments, e.g. car=active envs=2048",
    )
    p.add_argument("--at", type=int, default=2048, help="envs of the env rows")
    p.add_argument(
        "--envs",
        type=int,
        nargs="*",
        default=[64, 512],
        help="more env counts, measured once",
    )
    p.add_argument(
        "--warmup",
        type=int,
        default=bm.EPISODE_STEPS,
        help="untimed agent steps before the timed ones (one episode)",
    )
    p.add_argument("--steps", type=int, default=2000, help="timed agent steps per env")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--cores", type=int, default=min(os.cpu_count() or 1, 2))
    p.add_argument("--baseline", default=BASELINE)
    p.add_argument("--reference", default=REFERENCE)
    p.add_argument(
        "--no-baseline", action="store_true", help="no baseline, no reference"
    )
    p.add_argument("--no-torcs", action="store_true")
    p.add_argument("--torcs-laps", type=int, default=10)
    p.add_argument("--no-train", action="store_true")
    p.add_argument("--no-brax", action="store_true")
    p.add_argument("--brax-iterations", type=int, default=6)
    p.add_argument("--no-sb3", action="store_true")
    p.add_argument("--sb3-envs", type=int, default=24, help="SB3's envs (the paper's)")
    p.add_argument(
        "--out",
        default=str(BENCH / "RESULTS"),
        help="results path without suffix (.md and .json are written)",
    )
    args = p.parse_args()
    if args.worker:
        worker(args.worker)
        return
    if args.only:
        print(json.dumps(bm.MEASURES[args.only](**_parse_sets(args.set)), indent=1))
        return
    if args.repeats < 3:
        print(f"note: {args.repeats} repeats: no target can be called met (3 needed)")
    out = Path(args.out)
    history = previous_history(out.with_suffix(".json"))
    results = run_all(args)
    results["history"] = [*history, history_entry(results)]
    text = markdown(results)
    print()
    print(text)
    out.with_suffix(".json").write_text(json.dumps(results, indent=1, allow_nan=False))
    out.with_suffix(".md").write_text(text)
    print(f"written: {out.with_suffix('.md')}, {out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
