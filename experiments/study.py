"""The study's runs, resumable over many sessions: ``python experiments/study.py``.

Four stages (see ``experiments/RESULTS.md``, which states each selection criterion
before any run):

* ``select``: the action distribution and observation normalisation of the ``cpu``
  preset, chosen on the active and the passive car with seeds 0 and 1 at one env-step
  budget (``--budget``, default 20 M): ``clipped_gaussian`` (SB3), ``tanh_gaussian``,
  ``beta``, each without and with observation normalisation.
* ``campaign``: every car (``--cars``, default all three: active, passive and the
  fixed split, SPEC §7-8) with seeds 0, 1, 2 at the campaign budget (default 100 M),
  plus one run per car with the tyre skid factor 0.3 (SPEC §3), with the setting
  ``select`` chose (``--dist``, ``--norm``).
* ``levers``: the learner's levers (issue 22), one at a time from the preset of the
  time, on every car with seeds 0 and 1 at 40 M env steps (``--options``).
* ``campaign2``: the campaign again with the preset the levers chose (the wide
  trunk): every car with seeds 0, 1, 2 at 100 M env steps (``--budget``), the
  ``cpu`` preset otherwise as it is.
* ``long``: the active and the passive car's ``campaign2`` seed-0 runs continued to
  500 M env steps (:data:`LONG_CARS`): each starts from its ``campaign2`` run's
  final checkpoint, which that run's export keeps for it, with only ``total_steps``
  changed (a field a resume may change; the cpu preset's learning-rate horizon is
  fixed at 5e7, so nothing else depends on the budget).

``select``, ``campaign`` and ``levers`` ran with the preset's network of their time
(128-128, value layer 128; :data:`NETWORK_2026_12`), pinned in their runs' settings,
so that they keep their configs (and resume) whatever the preset's default becomes.

Each run lives in ``runs/study/<stage>/<name>`` (ignored by git) and is trained by the
ordinary trainer: an interrupted run (Ctrl-C, a crash, the end of a session) resumes
from its last checkpoint on the next call. After each chunk the small results are
copied into ``experiments/results/<stage>/<name>/``, the part that is committed:
``config.json``, ``metrics.csv``, ``evals/summary.jsonl`` and the policy exports
(``best_policy.msgpack``, ``policy.msgpack``), never the whole training state.

``--only PREFIX`` restricts a call to the runs whose name starts with it (two calls
with disjoint filters share the two cores); ``--minutes M`` stops (with a checkpoint)
after M minutes of wall time; ``--list`` prints the runs and their progress;
``summarize`` prints the tables of ``experiments/RESULTS.md`` from the committed
results.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import hashlib
import json
import math
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

# the machine a chunk ran on; the run and evaluation folders' file names
from a4wd_jax import host, lap_results, rundir

REPO = Path(__file__).resolve().parents[1]
RUNS = REPO / "runs" / "study"
RESULTS = REPO / "experiments" / "results"
KEEP = (
    rundir.CONFIG,
    rundir.METRICS,
    rundir.SUMMARY,
    rundir.BEST_POLICY,
    rundir.LATEST_POLICY,
    "chunks.jsonl",  # this script's own record of each chunk
)
DISTS = ("clipped_gaussian", "tanh_gaussian", "beta")
# The cpu preset's network before the levers stage chose the wide trunk (issue 22):
# what the select, campaign and levers stages ran with.
NETWORK_2026_12 = dict(trunk=(128, 128), value_layers=(128,))


@dataclasses.dataclass(frozen=True)
class Run:
    stage: str
    name: str
    overrides: dict


def run_name(car: str, dist: str, norm: bool, seed: int, skid: float = 0.0) -> str:
    tag = dist + ("_norm" if norm else "") + (f"_skid{skid:g}" if skid else "")
    return f"{car}_{tag}_s{seed}"


def select_runs(budget: int) -> list[Run]:
    """The selection grid, in the order RESULTS.md states (normalisation last)."""
    out = []
    grid = [
        (norm, seed, car, dist)
        for norm in (False, True)
        for seed in (0, 1)
        for car in ("active", "passive")
        for dist in DISTS
    ]
    for norm, seed, car, dist in grid:
        overrides = dict(
            NETWORK_2026_12,
            car=car,
            seed=seed,
            policy_dist=dist,
            normalize_obs=norm,
            total_steps=budget,
        )
        out.append(Run("select", run_name(car, dist, norm, seed), overrides))
    return out


def campaign_runs(budget: int, dist: str, norm: bool, cars) -> list[Run]:
    out = []
    for car in cars:
        for seed, skid in ((0, 0.0), (1, 0.0), (2, 0.0), (0, 0.3)):
            out.append(
                Run(
                    "campaign",
                    run_name(car, dist, norm, seed, skid),
                    dict(
                        NETWORK_2026_12,
                        car=car,
                        seed=seed,
                        skid_factor=skid,
                        policy_dist=dist,
                        normalize_obs=norm,
                        total_steps=budget,
                    ),
                )
            )
    return out


# The levers of the learner (issue 22; RESULTS.md §4 states the design and the
# criterion before any run): one change at a time from the cpu preset, each on every
# car with seeds 0 and 1 at LEVERS_BUDGET env steps, in this order (the most
# promising first, so that a stage cut short still answers the main question).
LEVERS_BUDGET = 40_000_000
LEVERS_SEEDS = (0, 1)
LEVERS_CARS = ("active", "passive", "fixed_split")
LEVERS = {
    "gsde": dict(use_sde=True),
    "stdcap": dict(std_cap_start=1.0, std_cap_end=0.1),
    "baseline": {},
    "wide": dict(trunk=(256, 256), value_layers=(256,)),
    # Amendment of 2026-12-21 18:10 UTC, after 22 M steps of gsde's first two runs
    # and before any other option ran (RESULTS.md §4): the trunk is shared with the
    # critic, whose returns inflate its features (|z| 0.68 -> 37 by 22 M), so gSDE's
    # spread |z| sigma reached 20 within 2 M steps. Runs after the registered four.
    "gsdelow": dict(use_sde=True, log_std_init=-3.0),
}


def levers_runs(budget: int, options=None) -> list[Run]:
    """The one-at-a-time stage: option x seed x car, options in LEVERS's order."""
    out = []
    for option in options or LEVERS:
        for seed in LEVERS_SEEDS:
            for car in LEVERS_CARS:
                overrides = dict(
                    NETWORK_2026_12,
                    **LEVERS[option],
                    car=car,
                    seed=seed,
                    total_steps=budget,
                )
                out.append(Run("levers", f"{option}_{car}_s{seed}", overrides))
    return out


CAMPAIGN2_BUDGET = 100_000_000


def campaign2_runs(budget: int, cars) -> list[Run]:
    """The campaign again (RESULTS.md §5): the cpu preset as it is now, every car in
    ``cars`` with seeds 0-2, seeds first (so that a stage cut short has every car)."""
    from a4wd_jax.config import preset

    base = preset("cpu")
    out = []
    for seed in CAMPAIGN_SEEDS:
        for car in cars:
            name = run_name(car, base.policy_dist, base.normalize_obs, seed)
            overrides = dict(car=car, seed=seed, total_steps=budget)
            out.append(Run("campaign2", name, overrides))
    return out


LONG_BUDGET = 500_000_000
LONG_CARS = ("active", "passive")
LONG_SEED = 0


def long_runs(budget: int) -> list[Run]:
    """The long runs (issue 22): each a ``campaign2`` run continued to ``budget``."""
    return [
        Run("long", r.name, dict(r.overrides, total_steps=budget))
        for r in campaign2_runs(CAMPAIGN2_BUDGET, LONG_CARS)
        if r.overrides["seed"] == LONG_SEED
    ]


def continues(run: Run) -> Run | None:
    """The run that ``run`` continues (a ``long`` run's ``campaign2`` run), or None."""
    if run.stage != "long":
        return None
    return Run("campaign2", run.name, dict(run.overrides, total_steps=CAMPAIGN2_BUDGET))


def continued(run: Run) -> bool:
    """Whether a ``long`` run continues ``run`` (so its export keeps its checkpoint
    when complete)."""
    return any(continues(r) == run for r in long_runs(LONG_BUDGET))


class NotStartableError(Exception):
    """A run that cannot start yet (a ``long`` run before its ``campaign2`` run is
    complete): the stage goes on with its other runs."""


def start_from_continued(run: Run) -> bool:
    """Start a ``long`` run that has no directory or export yet from a copy of the
    complete ``campaign2`` run it continues (its export's final checkpoint); True if
    it did. Raises NotStartableError while that run is not complete."""
    base = continues(run)
    dst = RUNS / run.stage / run.name
    if base is None or dst.exists() or (RESULTS / run.stage / run.name).exists():
        return False
    src = RESULTS / base.stage / base.name
    budget = base.overrides["total_steps"]
    if not (src / rundir.CHECKPOINT).exists() or exported_steps(base) < budget:
        raise NotStartableError(
            f"{run.stage}/{run.name} continues {base.stage}/{base.name}, which is not "
            f"complete with its checkpoint in {src} yet: train it first"
        )
    _copy_run_files(src, dst, ".starting")
    print(f"   started {dst} from {src} at {budget / 1e6:.0f} M", flush=True)
    return True


# What a run that is not complete also exports, so that another machine (a later
# session) resumes it: the checkpoint and the files a resume reads besides KEEP.
RESUME = (rundir.RUN, rundir.CHECKPOINT, rundir.BEST_AT_CHECKPOINT)


def export(run: Run, complete: bool = False) -> Path:
    """Copy the run's small results into experiments/results/<stage>/<name>.

    An incomplete run also exports its checkpoint (RESUME); a complete one drops it,
    unless a ``long`` run continues it (:func:`continued`).
    """
    src, dst = RUNS / run.stage / run.name, RESULTS / run.stage / run.name
    drop = complete and not continued(run)
    for rel in KEEP + RESUME:
        if rel in RESUME and drop:
            (dst / rel).unlink(missing_ok=True)
        elif (src / rel).exists():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            tmp = dst / (rel + ".tmp")
            shutil.copyfile(src / rel, tmp)
            tmp.replace(dst / rel)
    return dst


def _copy_run_files(src: Path, dst: Path, suffix: str) -> None:
    """Copy an export's KEEP and RESUME files into a new run directory ``dst``
    (through ``dst`` + ``suffix``, renamed when whole)."""
    tmp = dst.with_name(dst.name + suffix)
    shutil.rmtree(tmp, ignore_errors=True)
    for rel in KEEP + RESUME:
        if (src / rel).exists():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / rel, tmp / rel)
    tmp.replace(dst)


def restore(run: Run) -> bool:
    """Rebuild a lost run directory from its export's checkpoint; True if it did."""
    src, dst = RESULTS / run.stage / run.name, RUNS / run.stage / run.name
    if dst.exists() or not (src / rundir.CHECKPOINT).exists():
        return False
    _copy_run_files(src, dst, ".restoring")
    print(f"   restored {dst} from {src}", flush=True)
    return True


def steps_done(run_dir: Path) -> int:
    from a4wd_jax.rundir import checkpoint_meta

    meta = checkpoint_meta(run_dir) if run_dir.is_dir() else None
    return 0 if meta is None else int(meta["env_steps"])


def exported_steps(run: Run) -> int:
    """Env steps of the run's committed export (its metrics.csv's last row), or 0.

    Run directories live under runs/ (not committed) and are lost with the machine;
    a run whose export already reaches its budget is complete and is not trained
    again.
    """
    path = RESULTS / run.stage / run.name / rundir.METRICS
    try:
        rows = list(csv.DictReader(path.read_text().splitlines()))
    except OSError:
        return 0
    return int(float(rows[-1]["env_steps"])) if rows else 0


def train_run(run: Run, deadline: float) -> bool:
    """Train ``run`` until its budget or the deadline; True when it is complete."""
    from a4wd_jax import config as cfg
    from a4wd_jax import train
    from a4wd_jax.rundir import RunDir

    run_dir = RUNS / run.stage / run.name
    config = cfg.preset("cpu", **run.overrides).validate()
    if RunDir(run_dir).in_use():
        raise SystemExit(f"{run_dir} is in use by another process (see its run.lock)")
    restore(run) or start_from_continued(run)
    resume = RunDir(run_dir).has_checkpoint()
    if not resume and exported_steps(run) >= config.total_steps:
        return True  # complete in the committed export
    if run_dir.exists() and not resume:
        # Stopped before its first checkpoint: nothing to continue, start afresh.
        shutil.rmtree(run_dir)
    if resume:
        saved = cfg.TrainConfig.from_json((run_dir / rundir.CONFIG).read_text())
        if continues(run):  # a long run: only its budget differs from its start's
            saved = dataclasses.replace(saved, total_steps=config.total_steps)
        if saved != config:
            raise SystemExit(f"{run_dir}: its config.json differs from the study's")
        if steps_done(run_dir) >= config.total_steps:
            export(run, complete=True)
            return True
    trainer = train.Trainer(config)
    chunk = {
        "start_utc": _utc(),
        "env_steps_from": steps_done(run_dir),
        "commit": git_commit(),
        **machine(),
    }
    chunk["load_start"] = chunk.pop("load")
    if time.time() >= deadline:
        return False
    train.train(
        config,
        run_dir,
        resume=resume,
        progress=False,
        trainer=trainer,
        deadline=deadline if math.isfinite(deadline) else None,
    )
    complete = steps_done(run_dir) >= config.total_steps
    chunk.update(
        end_utc=_utc(), env_steps_to=steps_done(run_dir), load_end=os.getloadavg()
    )
    with open(run_dir / "chunks.jsonl", "a") as f:
        f.write(json.dumps(chunk) + "\n")
    export(run, complete=complete)
    return complete


def _utc() -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())


def git_commit() -> str:
    """The checked-out commit a chunk trains on ('+dirty' with uncommitted changes to
    the package)."""
    import subprocess

    def git(*a):
        return subprocess.run(
            ["git", *a], cwd=REPO, capture_output=True, text=True, check=False
        ).stdout.strip()

    head = git("rev-parse", "--short=12", "HEAD") or "unknown"
    dirty = git("status", "--porcelain", "--", "a4wd_jax", "experiments/study.py")
    return head + ("+dirty" if dirty else "")


def machine() -> dict:
    """Where a chunk of training ran: CPU model and `host.cpu_id`, the cores this
    process may use, the load average (1, 5, 15 min) and the XLA flags (one XLA
    thread per process when two runs share the cores)."""
    return {
        "cpu": host.cpu_model(),
        "cpu_id": host.cpu_id(),
        "cores": len(os.sched_getaffinity(0)),
        "cpu_count": os.cpu_count(),
        "load": os.getloadavg(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


# ------------------------------------------------------------------------------------
# Summaries (from the committed results only)


def _evals(run_dir: Path) -> list[dict]:
    path = run_dir / rundir.SUMMARY
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _metrics(run_dir: Path) -> list[dict]:
    path = run_dir / rundir.METRICS
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _num(x) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return math.nan
    return v


def run_summary(run_dir: Path) -> dict:
    """The numbers of one run that RESULTS.md reports."""
    evals, rows = _evals(run_dir), _metrics(run_dir)
    config = json.loads((run_dir / rundir.CONFIG).read_text())
    steps = int(rows[-1]["env_steps"]) if rows else 0
    finished = [e for e in evals if e.get("finished")]
    best = min(finished, key=lambda e: e["lap_time"]) if finished else None
    last = evals[-1] if evals else None
    first_det = finished[0] if finished else None
    first_sampled = next(
        (r for r in rows if _num(r["laps_explored"]) > 0), None
    )  # first iteration with a finished sampled lap

    # Training wall time up to each row: the gaps between rows, except pauses between
    # sessions (a gap over 5 min counts as the iteration's own duration; an iteration
    # that itself lasted over 5 min was paused inside, and counts as a median one).
    elapsed, clock, owns = {}, 0.0, []
    for prev, row in zip([None, *rows[:-1]], rows, strict=True):
        own = 0.0
        if _num(row["env_steps_per_s"]) > 0:
            own = (
                int(row["env_steps"]) - int(prev["env_steps"] if prev else 0)
            ) / _num(row["env_steps_per_s"])
        owns.append(own)
    typical = statistics.median(owns) if owns else 0.0
    for prev, row, own in zip([None, *rows[:-1]], rows, owns, strict=True):
        gap = _num(row["wall_time"]) - _num(prev["wall_time"]) if prev else own
        clock += gap if 0.0 <= gap <= 300.0 else (own if own <= 300.0 else typical)
        elapsed[row["iteration"]] = clock

    def minutes(row):
        return elapsed[row["iteration"]] / 60.0 if row else math.nan

    return {
        "name": run_dir.name,
        "car": config["car"],
        "seed": config["seed"],
        "policy_dist": config.get("policy_dist", "unclipped_gaussian"),
        "normalize_obs": config.get("normalize_obs", False),
        "skid_factor": config.get("skid_factor", 0.0),
        "env_steps": steps,
        "budget": config["total_steps"],
        "best_lap": best["lap_time"] if best else math.nan,
        "best_lap_steps": best["env_steps"] if best else None,
        "final_lap": last["lap_time"] if last and last.get("finished") else math.nan,
        "final_distance": last["distance"] if last else math.nan,
        "max_distance": max((e["distance"] for e in evals), default=math.nan),
        "first_det_steps": first_det["env_steps"] if first_det else None,
        "first_det_minutes": minutes(
            next(r for r in rows if int(r["env_steps"]) >= first_det["env_steps"])
        )
        if first_det
        else math.nan,
        "first_sampled_steps": int(first_sampled["env_steps"])
        if first_sampled
        else None,
        "first_sampled_minutes": minutes(first_sampled),
        "best_sampled_lap": min(
            (x for r in rows if math.isfinite(x := _num(r["lap_time_explored_best"]))),
            default=math.nan,
        ),
        "wall_minutes": minutes(rows[-1]) if rows else math.nan,
        "best_eval": best,
    }


def score(runs: list[dict]) -> tuple:
    """The selection criterion of RESULTS.md (smaller is better), for one option.

    1. the median over its (car, seed) runs of the best deterministic lap, a run
       without a finished lap counting as infinitely slow;
    2. then the number of runs with a finished deterministic lap (more is better);
    3. then the median of the best deterministic evaluation distance (more is
       better).
    """
    return _median_then_count_then_distance(runs, "best_lap")


def _median_then_count_then_distance(runs: list[dict], key: str) -> tuple:
    """Both stages' criterion on ``r[key]`` (no value: infinitely slow): its median,
    then more runs with a value, then the furthest median distance."""
    laps = [r[key] if math.isfinite(r[key]) else math.inf for r in runs]
    dist = [d if math.isfinite(d := r["max_distance"]) else -math.inf for r in runs]
    return (
        statistics.median(laps),
        -sum(math.isfinite(x) for x in laps),
        -statistics.median(dist),
    )


def _fmt(x, spec=".2f", none="-"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return format(x, spec)


def _millions(steps) -> str:
    return "-" if steps is None else f"{steps / 1e6:.1f} M"


def _at(steps, minutes) -> str:
    """'12.3 M (41 min)': env steps and training wall time."""
    return "-" if steps is None else f"{steps / 1e6:.1f} M ({minutes:.0f} min)"


def summarize_select() -> str:
    base = RESULTS / "select"
    runs = [run_summary(p) for p in sorted(base.glob("*")) if p.is_dir()]
    lines = [
        "| option | car | seed | env steps | wall [min] | best det. lap [s] | at step "
        "| final det. lap [s] | max det. distance [m] | first det. lap at | first "
        "sampled lap at | best sampled lap [s] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    options: dict[str, list[dict]] = {}
    for r in runs:
        opt = r["policy_dist"] + (" + obs norm" if r["normalize_obs"] else "")
        options.setdefault(opt, []).append(r)
        first = r["first_sampled_steps"]
        det = r["first_det_steps"]
        lines.append(
            f"| {opt} | {r['car']} | {r['seed']} | {r['env_steps'] / 1e6:.1f} M | "
            f"{_fmt(r['wall_minutes'], '.0f')} | {_fmt(r['best_lap'])} | "
            f"{_millions(r['best_lap_steps'])} | "
            f"{_fmt(r['final_lap'])} | {_fmt(r['max_distance'], '.0f')} | "
            f"{_at(det, r['first_det_minutes'])} | "
            f"{_at(first, r['first_sampled_minutes'])} | "
            f"{_fmt(r['best_sampled_lap'])} |"
        )
    lines += [
        "",
        "| option | runs | complete | median best det. lap [s] | det. laps | "
        "median max det. distance [m] | rank |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    # Ranked only once every option has its four complete runs (RESULTS.md §1).
    done = len(options) == 2 * len(DISTS) and all(
        len(rs) == 4 and all(r["env_steps"] >= r["budget"] for r in rs)
        for rs in options.values()
    )
    ranked = sorted(options.items(), key=lambda kv: score(kv[1]))
    for rank, (opt, rs) in enumerate(ranked, start=1):
        sc = score(rs)
        complete = sum(r["env_steps"] >= r["budget"] for r in rs)
        lines.append(
            f"| {opt} | {len(rs)} | {complete} | {_fmt(sc[0])} | {-sc[1]} | "
            f"{_fmt(-sc[2], '.0f')} | {rank if done else 'partial'} |"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------------------
# The campaign's summary: runs, per-car medians, the findings and the targets

CAMPAIGN_SEEDS = (0, 1, 2)
# [s] each car's QSS standing-start lap on brondehach (RESULTS.md §2, made by
# experiments/references_table.py): the levers' criterion's denominator.
QSS_STANDING = {"active": 73.75, "passive": 75.01, "fixed_split": 74.38}


def reference_laps(cars) -> dict:
    """car -> {"QSS": its QSS standing lap, "classical": its classical controller's
    committed lap (experiments/results/classical/<car>, where finished)} [s]."""
    out = {}
    for car in cars:
        refs = {"QSS": QSS_STANDING[car]} if car in QSS_STANDING else {}
        path = RESULTS / "classical" / car / lap_results.SUMMARY
        if path.exists():
            lap = json.loads(path.read_text())["laps"][0]
            if lap["finished"]:
                refs["classical"] = lap["lap_time"]
        out[car] = refs
    return out


FIGURE = REPO / "docs" / "results" / "campaign_learning_curves.png"
LAP_FIGURES = REPO / "docs" / "results" / "campaign"  # `report` of the median laps


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# The code a deterministic lap depends on besides the policy and config.json: a
# change to any of these files re-evaluates the cached laps.
EVAL_CODE = (
    "cars.py",
    "distributions.py",
    "dynamics.py",
    "env.py",
    "evaluate.py",
    "policy_eval.py",
    "lap_results.py",
    "lidar.py",
    "networks.py",
    "normalization.py",
    "powertrain.py",
    "tire.py",
    "track.py",
    "train.py",
    "wrappers.py",
)


# The instruction set XLA's CPU backend compiles a re-drive for. A deterministic lap
# is chaotic in the last ulp, and XLA targets the host's own ISA: the campaign's
# active seed-0 best policy, driven by one commit (44e409f) on one machine (AMD EPYC,
# AVX2), left the road at 1,988 m natively, lapped in 92.91 s under AVX and in
# 91.81 s under SSE4.2; the summary committed from an earlier machine read 91.83 s.
# Re-drives pin the ISA that every machine seen so far has, so that a machine with
# AVX-512 compiles them as an AVX2 one does, as far as the ISA goes: an AVX-512 AMD
# EPYC of another generation (family 26) re-drove a committed active lap (82.26 s)
# at 82.34 s under the pin (docs/study.md), so summaries record `host.cpu_id`.
EVAL_XLA_FLAGS = "--xla_cpu_max_isa=AVX2"


_ISA_PINNED = False  # set by pin_eval_isa, before this process's backend started


def pin_eval_isa() -> None:
    """Set :data:`EVAL_XLA_FLAGS` in ``XLA_FLAGS`` (replacing any other
    ``--xla_cpu_max_isa``) before JAX starts its backend.

    Raises:
      RuntimeError: the backend is already running, so the flag would be ignored.
    """
    global _ISA_PINNED
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "pin_eval_isa: JAX's backend is already initialised; XLA_FLAGS would be "
            "ignored (call it before the first computation)"
        )
    name = EVAL_XLA_FLAGS.split("=", 1)[0]
    kept = [
        f for f in os.environ.get("XLA_FLAGS", "").split() if f.split("=")[0] != name
    ]
    os.environ["XLA_FLAGS"] = " ".join([*kept, EVAL_XLA_FLAGS])
    _ISA_PINNED = True


def eval_key(export_dir: Path, policy: Path) -> str:
    """SHA-256 over the policy file, the run's config.json, :data:`EVAL_CODE` and the
    re-drive's XLA flags (:data:`EVAL_XLA_FLAGS`)."""
    h = hashlib.sha256()
    h.update(EVAL_XLA_FLAGS.encode() + b"\0")
    package = REPO / "a4wd_jax"
    for path in (policy, export_dir / rundir.CONFIG, *(package / f for f in EVAL_CODE)):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def policy_lap(export_dir: Path, which: str) -> dict | None:
    """The deterministic lap of a run's exported ``best`` or ``latest`` policy.

    Evaluated by `a4wd_jax.evaluate` into ``evaluation/<which>/`` (``lap_0.npz``,
    ``summary.json``, written into a temporary folder and renamed when complete) and
    read from there while :func:`eval_key` (policy, config and the evaluation's code)
    is unchanged; None when the run has no such policy.
    """
    from a4wd_jax.files import json_safe
    from a4wd_jax.rundir import BEST_POLICY, LATEST_POLICY

    policy = export_dir / (BEST_POLICY if which == "best" else LATEST_POLICY)
    if not policy.exists():
        return None
    out, key = export_dir / rundir.EVALUATION / which, eval_key(export_dir, policy)
    cached = out / lap_results.SUMMARY
    if cached.exists() and (out / lap_results.lap_file(0)).exists():
        summary = json.loads(cached.read_text())
        if summary.get("eval_key") == key:
            return summary
    if not _ISA_PINNED or EVAL_XLA_FLAGS not in os.environ.get("XLA_FLAGS", "").split():
        raise RuntimeError(
            f"policy_lap: re-drives run under XLA_FLAGS={EVAL_XLA_FLAGS!r} "
            "(call pin_eval_isa() first; `study.py summarize` does)"
        )
    from a4wd_jax.evaluate import evaluate

    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    summary = evaluate(export_dir, checkpoint=which, out=tmp)
    where = export_dir.resolve()
    if where.is_relative_to(REPO):  # committed summaries name no machine's paths
        where = where.relative_to(REPO)
    here = machine()
    summary.update(
        run_dir=str(where), eval_key=key, machine=here["cpu"], cpu_id=here["cpu_id"]
    )
    summary = json_safe(summary)
    (tmp / lap_results.SUMMARY).write_text(
        json.dumps(summary, indent=2, allow_nan=False)
    )
    shutil.rmtree(out, ignore_errors=True)
    tmp.replace(out)
    return summary


def lap_analysis(export_dir: Path, which: str = "best") -> dict | None:
    """`a4wd_jax.analysis.analyse` of a policy's lap (None if it did not finish)."""
    from a4wd_jax import analysis as an
    from a4wd_jax import track as trk

    summary = policy_lap(export_dir, which)
    if summary is None or not summary["laps"][0]["finished"]:
        return None
    tel, _ = an.load_telemetry(
        export_dir / rundir.EVALUATION / which / lap_results.lap_file(0)
    )
    track = trk.to_numpy(trk.load(summary["track"]))
    length = float(track["length"])
    turns = an.turns_for(summary["track"], track["curvature"], length)
    return an.analyse(tel, turns, length)


def chunk_machines(export_dir: Path) -> str:
    """'AMD EPYC x2, load 1.9-2.6': the CPUs (with `host.cpu_id` where a chunk
    recorded it) and load averages of a run's chunks."""
    path = export_dir / "chunks.jsonl"
    if not path.exists():
        return "-"
    chunks = []
    for line in path.read_text().splitlines():
        try:
            chunks.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line torn by a crash: the others still say where it ran
    cpus = sorted({f"{host.cpu_label(c)} x{c.get('cores', '?')}" for c in chunks})
    loads = [c[k][0] for c in chunks for k in ("load_start", "load_end") if k in c]
    if not cpus:
        return "-"
    load = f"load {min(loads):.1f}-{max(loads):.1f}" if loads else "load ?"
    return f"{', '.join(cpus)}, {load}"


def _median_range(values, spec=".2f") -> str:
    """'87.1 [86.7, 88.0] (3)' over the finite values; '-' if none."""
    fin = [v for v in values if v is not None and math.isfinite(v)]
    if not fin:
        return "-"
    return (
        f"{format(statistics.median(fin), spec)} [{format(min(fin), spec)}, "
        f"{format(max(fin), spec)}] ({len(fin)})"
    )


def campaign_runs_table(runs: list[dict]) -> list[str]:
    lines = [
        "| car | seed | skid | env steps | wall [min] | best det. lap [s] | at step | "
        "best policy's lap now [s] | its median of 5 offset laps now [s] (finished) | "
        "final det. lap [s] | max det. distance [m] | "
        "first sampled lap at | first det. lap at | machine |",
        "|" + " --- |" * 14,
    ]
    for r in runs:
        now = r["best_now"]
        lines.append(
            f"| {r['car']} | {r['seed']} | {r['skid_factor']:g} | "
            f"{r['env_steps'] / 1e6:.1f} / {r['budget'] / 1e6:.0f} M | "
            f"{_fmt(r['wall_minutes'], '.0f')} | {_fmt(r['best_lap'])} | "
            f"{_millions(r['best_lap_steps'])} | "
            f"{_fmt(now['lap_time']) if now and now['finished'] else '-'} | "
            f"{_robust_cell(r.get('best_robust'))} | "
            f"{_fmt(r['final_lap'])} | {_fmt(r['max_distance'], '.0f')} | "
            f"{_at(r['first_sampled_steps'], r['first_sampled_minutes'])} | "
            f"{_at(r['first_det_steps'], r['first_det_minutes'])} | {r['machine']} |"
        )
    return lines


def campaign_car_table(by_car: dict[str, list[dict]]) -> list[str]:
    """Per car over its complete runs of seeds 0-2 (skid 0): median [min, max] (count
    of finite values)."""
    lines = [
        "| car | complete runs | best det. lap [s] | final det. lap [s] | "
        "first det. lap [M steps] | first sampled lap [M steps] |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for car, runs in by_car.items():
        rs = [r for r in runs if _complete(r)]

        def millions(key, rs=rs):
            return [r[key] / 1e6 if r[key] is not None else None for r in rs]

        lines.append(
            f"| {car} | {len(rs)} of {len(CAMPAIGN_SEEDS)} | "
            f"{_median_range([r['best_lap'] for r in rs])} | "
            f"{_median_range([r['final_lap'] for r in rs])} | "
            f"{_median_range(millions('first_det_steps'), '.1f')} | "
            f"{_median_range(millions('first_sampled_steps'), '.1f')} |"
        )
    return lines


def _car_median(laps: list[dict], path: tuple) -> float:
    """Median over a car's analysed laps of one number (a key path into analyse's
    output); NaN when none has it."""
    vals = []
    for lap in laps:
        v = lap
        for k in path:
            v = v.get(k) if isinstance(v, dict) else None
        if v is not None and math.isfinite(v):
            vals.append(v)
    return statistics.median(vals) if vals else math.nan


FINDING_ROWS = (
    ("lap time [s]", ("lap", "lap_time"), ".2f"),
    ("combined g, braking [g]", ("findings", "braking_g"), ".3f"),
    ("combined g, turn-in [g]", ("findings", "turn_in_g"), ".3f"),
    ("combined g, braking + turn-in [g]", ("findings", "entry_g"), ".3f"),
    ("combined g, mid-corner [g]", ("phases", "mid_corner", "mean"), ".3f"),
    ("combined g, exit [g]", ("phases", "exit", "mean"), ".3f"),
    ("mid-corner road-wheel steer [deg]", ("findings", "mid_corner_steer_deg"), ".2f"),
    (
        "mid-corner net torque, inside [N m]",
        ("findings", "mid_corner_net_inside"),
        ".0f",
    ),
    (
        "mid-corner net torque, outside [N m]",
        ("findings", "mid_corner_net_outside"),
        ".0f",
    ),
    (
        "inside rear brakes (turn-in, mid) [share]",
        ("findings", "inside_rear_braking"),
        ".3f",
    ),
    ("corner drive torque, inside [N m]", ("findings", "corner_drive_inside"), ".0f"),
    ("corner drive torque, outside [N m]", ("findings", "corner_drive_outside"), ".0f"),
    (
        "medium corners, rear share of brake torque",
        ("findings", "medium_brake_rear_share"),
        ".3f",
    ),
    (
        "hard braking with all four wheels [share]",
        ("wheels", "four_wheel_braking"),
        ".3f",
    ),
    ("deceleration p95 in braking zones [g]", ("wheels", "decel_p95"), ".3f"),
    (
        "wheels driving and braking at once [share]",
        ("wheels", "drive_and_brake"),
        ".3f",
    ),
    (
        "corr(direct yaw moment, a_y), corners",
        ("wheels", "yaw_moment", "corr_total"),
        ".3f",
    ),
    (
        "corr(direct yaw moment, a_y), front",
        ("wheels", "yaw_moment", "corr_front"),
        ".3f",
    ),
    (
        "corr(direct yaw moment, a_y), rear",
        ("wheels", "yaw_moment", "corr_rear"),
        ".3f",
    ),
) + tuple(
    (
        f"direct yaw moment, {p.replace('_', '-')} [N m] (mean a_y [g])",
        ("wheels", "yaw_moment", "phases", p, "moment_mean"),
        ".0f",
    )
    for p in ("braking", "turn_in", "mid_corner", "exit")
)


def findings_table(laps: dict[str, list[dict]]) -> list[str]:
    """Per car the median over its seeds' best-policy laps of each finding's number."""
    cars = list(laps)
    lines = [
        "| quantity (median over the seeds' best laps) | "
        + " | ".join(
            f"{c} ({len(laps[c])} of {len(CAMPAIGN_SEEDS)} laps)" for c in cars
        )
        + " |",
        "| --- |" + " ---: |" * len(cars),
    ]
    for label, path, spec in FINDING_ROWS:
        cells = []
        for c in cars:
            v = _fmt(_car_median(laps[c], path), spec)
            if path[-1] == "moment_mean":
                ay = _car_median(laps[c], (*path[:-1], "ay_mean"))
                v += f" ({_fmt(ay, '.2f')})"
            cells.append(v)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def _lap_or_inf(r: dict) -> float:
    return r["best_lap"] if math.isfinite(r["best_lap"]) else math.inf


def _steps_or_inf(steps) -> float:
    """Env steps of a milestone, a run that never reached it counting as infinitely
    late (as a lap never finished counts as infinitely slow)."""
    return math.inf if steps is None else steps


@dataclasses.dataclass(frozen=True)
class Evidence:
    """What a comparison stands on: the cars' runs and their analysed best laps."""

    by_car: dict  # car -> its run summaries (seeds of CAMPAIGN_SEEDS, skid 0)
    laps: dict  # car -> analyse() of each seed's best-policy lap that finished

    def runs_final(self, *cars) -> bool:
        """Every seed of every car named has its complete run."""
        return all(
            sorted(r["seed"] for r in self.by_car.get(c, [])) == list(CAMPAIGN_SEEDS)
            and all(r["env_steps"] >= r["budget"] for r in self.by_car[c])
            for c in cars
        )

    def laps_final(self, *cars) -> bool:
        """Complete runs and an analysed (finished) best lap for every seed."""
        return self.runs_final(*cars) and all(
            len(self.laps.get(c, [])) == len(CAMPAIGN_SEEDS) for c in cars
        )

    def basis(self, *cars) -> str:
        """'active 2 of 3 runs complete, 1 lap; ...'."""
        return "; ".join(
            f"{c} {sum(r['env_steps'] >= r['budget'] for r in self.by_car.get(c, []))}"
            f" of {len(CAMPAIGN_SEEDS)} runs complete, {len(self.laps.get(c, []))} "
            "analysed laps"
            for c in cars
        )

    def median(self, car: str, *path) -> float:
        return _car_median(self.laps.get(car, []), path)

    def complete(self, car: str) -> list[dict]:
        """The car's runs that reached their budget: every median is over these (a
        run still in progress would count as infinitely slow before it laps)."""
        return [r for r in self.by_car.get(car, []) if _complete(r)]


def _complete(r: dict) -> bool:
    return r["env_steps"] >= r["budget"]


def _verdict(ok: bool | None, final: bool = True) -> str:
    """The verdict word: provisional until the evidence is complete."""
    if ok is None:
        return "**not measurable yet**"
    word = "confirmed" if ok else "not confirmed"
    return f"**{word}**" if final else f"*provisionally {word}*"


def _known(*xs) -> bool:
    return all(math.isfinite(x) for x in xs)


def finding_1(ev: Evidence) -> str:
    act, pas = ev.complete("active"), ev.complete("passive")
    ta = statistics.median([_lap_or_inf(r) for r in act]) if act else math.nan
    tp = statistics.median([_lap_or_inf(r) for r in pas]) if pas else math.nan
    ok = None if not (act and pas) or ta == tp == math.inf else ta < tp
    return (
        f"1. Active faster than passive (median best deterministic lap over the seeds, "
        f"a run without one infinitely slow): active {_fmt(ta)} s, passive "
        f"{_fmt(tp)} s: {_verdict(ok, ev.runs_final('active', 'passive'))}."
    )


def finding_2(ev: Evidence) -> str:
    ea, ep = (
        ev.median("active", "findings", "entry_g"),
        ev.median("passive", "findings", "entry_g"),
    )
    gain = 100.0 * (ea / ep - 1.0) if _known(ea, ep) else math.nan
    ok = None if not _known(gain) else gain >= 12.5
    return (
        "2. About 25 % more combined g in braking and turn-in: active "
        f"{_fmt(ea, '.3f')} g, passive {_fmt(ep, '.3f')} g, gain "
        f"{_fmt(gain, '+.1f')} % (confirmed if at least half the study's 25 %): "
        f"{_verdict(ok, ev.laps_final('active', 'passive'))}."
    )


def finding_3(ev: Evidence) -> str:
    f = ("findings",)
    sa, sp = (ev.median(c, *f, "mid_corner_steer_deg") for c in ("active", "passive"))
    ni = ev.median("active", *f, "mid_corner_net_inside")
    no = ev.median("active", *f, "mid_corner_net_outside")
    ra, rp = (ev.median(c, *f, "inside_rear_braking") for c in ("active", "passive"))
    ok = None if not _known(sa, sp, ni, no, ra, rp) else sa < sp and ni < no and ra > rp
    return (
        f"3. Less mid-corner steering, inside wheels' torque cut, inside-rear braking: "
        f"steer active {_fmt(sa)} deg against passive {_fmt(sp)} deg; active "
        f"mid-corner net torque inside {_fmt(ni, '.0f')} N m against outside "
        f"{_fmt(no, '.0f')} N m; the inside rear braking harder than the outside "
        f"rear in {_fmt(ra, '.3f')} of the turn-in and mid-corner samples (passive "
        f"{_fmt(rp, '.3f')}): {_verdict(ok, ev.laps_final('active', 'passive'))}."
    )


def finding_4(ev: Evidence) -> str:
    f = ("findings",)
    di = ev.median("active", *f, "corner_drive_inside")
    do = ev.median("active", *f, "corner_drive_outside")
    ba, bp = (
        ev.median(c, *f, "medium_brake_rear_share") for c in ("active", "passive")
    )
    ok = None if not _known(di, do, ba, bp) else do > di and ba > 0.5 and ba > bp
    return (
        f"4. Outside wheels above inside wheels in torque, rear-biased braking in the "
        f"medium corners: active corner drive torque outside {_fmt(do, '.0f')} N m "
        f"against inside {_fmt(di, '.0f')} N m; rear share of the brake torque in "
        f"the medium corners' braking zones active {_fmt(ba, '.3f')}, passive "
        f"{_fmt(bp, '.3f')} (its fixed brake split): "
        f"{_verdict(ok, ev.laps_final('active', 'passive'))}."
    )


def finding_5(ev: Evidence) -> str:
    parts, oks = [], []
    for car in ev.by_car:
        rs = ev.complete(car)
        if not rs:
            continue
        fs = statistics.median(_steps_or_inf(r["first_sampled_steps"]) for r in rs)
        fd = statistics.median(_steps_or_inf(r["first_det_steps"]) for r in rs)
        if fs == fd == math.inf:
            continue
        parts.append(
            f"{car} {_fmt(fs / 1e6, '.1f')} M against {_fmt(fd / 1e6, '.1f')} M"
        )
        oks.append(fs < fd)
    ok = all(oks) if oks else None
    return (
        "5. Sampled laps long before deterministic laps (median env steps of the first "
        "of each, a run without one infinitely late): "
        f"{'; '.join(parts) or 'no car has either yet'}: "
        f"{_verdict(ok, ev.runs_final(*ev.by_car))}."
    )


def findings_lines(ev: Evidence) -> list[str]:
    """The study's findings (1)-(5), each with our number (medians over the complete
    runs) and a verdict (provisional until every seed's run is complete and, for
    (2)-(4), every seed's best lap is analysed), and what they stand on."""
    return [
        f"Evidence: {ev.basis(*ev.by_car)} (medians over the complete runs).",
        "",
        *(f(ev) for f in (finding_1, finding_2, finding_3, finding_4, finding_5)),
    ]


def _finished(lap: dict | None) -> bool:
    return bool(lap and lap["finished"])


def classical_analysis(car: str) -> dict | None:
    """`a4wd_jax.analysis.analyse` of the committed classical controller's lap."""
    from a4wd_jax import analysis as an
    from a4wd_jax import track as trk

    folder = RESULTS / "classical" / car
    if not (folder / lap_results.SUMMARY).exists():
        return None
    summary = json.loads((folder / lap_results.SUMMARY).read_text())
    if not summary["laps"][0]["finished"]:
        return None
    tel, _ = an.load_telemetry(folder / lap_results.lap_file(0))
    track = trk.to_numpy(trk.load(summary["track"]))
    length = float(track["length"])
    return an.analyse(
        tel, an.turns_for(summary["track"], track["curvature"], length), length
    )


TV_ROWS = (
    ("moment into the turn [N m]", "moment_into", ".0f"),
    ("outside - inside net torque [N m per wheel]", "outside_minus_inside", ".0f"),
    ("corr(moment, a_y)", "corr", "+.2f"),
)


def torque_vectoring_lines(ev: Evidence) -> list[str]:
    """Per corner phase the PPO cars' torque vectoring (median over the analysed
    best laps) beside the classical controller's, and what counts as learned."""
    from a4wd_jax.analysis import PHASES

    columns = []
    for car in ev.by_car:
        columns.append((f"PPO {car}", ev.laps.get(car, [])))
        ref = classical_analysis(car)
        columns.append((f"classical {car}", [ref] if ref else []))
    lines = [
        "| phase | figure | " + " | ".join(c for c, _ in columns) + " |",
        "|" + " --- |" * (2 + len(columns)),
    ]
    for phase in PHASES:
        for label, key, spec in TV_ROWS:
            cells = [
                _fmt(_car_median(laps, ("torque_vectoring", phase, key)), spec)
                for _, laps in columns
            ]
            lines.append(f"| {phase} | {label} | " + " | ".join(cells) + " |")

    def value(car, phase, key, laps=None):
        return _car_median(
            laps if laps is not None else ev.laps.get(car, []),
            ("torque_vectoring", phase, key),
        )

    drive = ("mid_corner", "exit")
    active = [value("active", p, "moment_into") for p in drive]
    split = [value("active", p, "outside_minus_inside") for p in drive]
    one_pedal = [
        value(c, p, "moment_into") for c in ("passive", "fixed_split") for p in drive
    ]
    learned = (
        all(math.isfinite(x) and x > 0 for x in active + split)
        and all(math.isfinite(x) for x in one_pedal)
        and min(active) > max(one_pedal)
    )
    shown = ", ".join(
        f"{p} {_fmt(m, '.0f')} N m" for p, m in zip(drive, active, strict=True)
    )
    return [
        *lines,
        "",
        "What counts as learned torque vectoring: in the driven phases (mid-corner and "
        "exit) the active car's wheel forces turn it into the corner (a positive "
        "moment into the turn), made by its torques (the outside wheels' net torque "
        "above the inside wheels'), and by more than the one-pedal cars' moment, "
        "which their equal torques leave to load transfer alone. The braking phases "
        "are not the test: braking every tyre at its grip makes the loaded outside "
        "wheels brake hardest, a moment out of the turn, for any good driver (the "
        "classical controller's own lap scores a negative correlation over all "
        f"phases). Active car: {shown}: "
        f"**{'learned' if learned else 'not shown'}**.",
    ]


def targets_lines(ev: Evidence) -> list[str]:
    """The study issue's targets, measured."""
    four = ev.median("active", "wheels", "four_wheel_braking")
    da, dp = (ev.median(c, "wheels", "decel_p95") for c in ("active", "passive"))
    corr = ev.median("active", "wheels", "yaw_moment", "corr_total")

    def robust(r):
        e = r.get("best_robust") or {}
        if not e.get("laps"):
            return ""
        done = round(_num(e.get("finish_rate")) * len(e["laps"]))
        return f", {done} of {len(e['laps'])} offset laps"

    lapped = [
        f"{r['car']} s{r['seed']}: {'yes' if _finished(r['best_now']) else 'no'}"
        f"{robust(r)}"
        for rs in ev.by_car.values()
        for r in rs
    ]
    return [
        f"- Active car's hard braking (a_x < -1 g) with all four wheels: "
        f"{_fmt(four, '.3f')} (target >= 0.8); 95th-percentile deceleration in the "
        f"braking zones active {_fmt(da, '.3f')} g, passive {_fmt(dp, '.3f')} g "
        "(target: active >= passive).",
        f"- Direct yaw moment of the active car's wheel forces against a_y over the "
        f"corner phases: correlation {_fmt(corr, '+.3f')} (target >= +0.5: the moment "
        "turns the car into the corner; per phase in the table above).",
        "- Every seed's best policy laps now (re-evaluated from the committed file; "
        "and how many of its 5 laps from starts offset by up to 1 mm finish): "
        + ("; ".join(lapped) or "no run yet")
        + ".",
    ]


def seed_bands(dirs_by_car: dict) -> dict:
    """Per car, `analysis.seed_band` of the deterministic evaluations' lap time
    (inf when not finished) and distance against env steps."""
    from a4wd_jax import analysis as an

    bands = {}
    for car, dirs in dirs_by_car.items():
        laps, dist = [], []
        for d in dirs:
            ev = _evals(d)
            steps = [e["env_steps"] for e in ev]
            laps.append(
                (steps, [e["lap_time"] if e.get("finished") else math.inf for e in ev])
            )
            dist.append((steps, [e["distance"] for e in ev]))
        bands[car] = {
            "lap_time": an.seed_band(laps),
            "distance": an.seed_band(dist),
            "lap_points": laps,
        }
    return bands


def campaign_evidence(runs: list[dict], dist: str, norm: bool) -> Evidence:
    """The runs the findings stand on: seeds 0-2 at skid factor 0 with the campaign's
    setting (runs of another setting are listed in the table but not counted)."""
    from a4wd_jax.cars import KINDS

    main = [
        r
        for r in runs
        if r["skid_factor"] == 0
        and r["seed"] in CAMPAIGN_SEEDS
        and (r["policy_dist"], r["normalize_obs"]) == (dist, norm)
    ]
    seen = [(r["car"], r["seed"]) for r in main]
    if len(seen) != len(set(seen)):
        raise SystemExit(f"two campaign runs of one (car, seed) among {sorted(seen)}")
    by_car = {c: [r for r in main if r["car"] == c] for c in KINDS}
    by_car = {c: rs for c, rs in by_car.items() if rs}
    laps = {
        c: [x for r in rs if _complete(r) and (x := lap_analysis(r["dir"]))]
        for c, rs in by_car.items()
    }
    return Evidence(by_car, laps)


def median_seed_laps(ev: Evidence) -> dict[str, tuple[int, Path]]:
    """Per car the seed whose best-policy lap is the median of the finished ones
    of its complete runs (of two, the faster) and that lap's telemetry file."""
    out = {}
    for car, rs in ev.by_car.items():
        laps = []
        for r in rs:
            path = r["dir"] / rundir.EVALUATION / "best" / lap_results.lap_file(0)
            if _complete(r) and _finished(r.get("best_now")) and path.exists():
                laps.append((r["best_now"]["lap_time"], r["seed"], path))
        if laps:
            laps.sort()
            _, seed, path = laps[(len(laps) - 1) // 2]
            out[car] = (seed, path)
    return out


def drop_stale_figures(out: Path, figures: dict[str, str | list[str]]) -> list[Path]:
    """Delete the PNGs under ``out`` (the study's own figure folder) that the report
    just written did not draw, e.g. the laps of a car whose median-seed best policy
    no longer finishes; return them."""
    drawn = set()
    for v in figures.values():
        for f in [v] if isinstance(v, str) else v:
            drawn.add((REPO / f).resolve())
    stale = [f for f in sorted(out.rglob("*.png")) if f.resolve() not in drawn]
    for f in stale:
        f.unlink()
    return stale


def lap_figures(ev: Evidence, out: Path = LAP_FIGURES) -> list[str]:
    """`a4wd_jax.report`'s figures of every car's median-seed best lap, overlaid
    (active first); the lines of RESULTS.md that show them."""
    from a4wd_jax.report import write_report

    picks = median_seed_laps(ev)
    if not picks:
        drop_stale_figures(out, {})
        return []
    labels = [f"PPO {car} s{seed}" for car, (seed, _) in picks.items()]
    specs = [os.path.relpath(p, REPO) for _, p in picks.values()]
    with contextlib.chdir(REPO):  # analysis.json names the laps relative to the repo
        report = write_report(specs, out=os.path.relpath(out, REPO), labels=labels)
    rel = os.path.relpath(out, REPO / "experiments")
    figures = report["figures"]
    drop_stale_figures(out, figures)
    names = [k for k in figures if k in ("gg", "phases") or k.startswith("lap_")]
    lines = [
        "Each car's median-seed best lap (" + ", ".join(labels) + "), by "
        "`python -m a4wd_jax.report` (all figures and `analysis.json` in "
        f"`{os.path.relpath(out, REPO)}/`):",
        "",
    ]
    lines += [f"![{n}]({rel}/{Path(figures[n]).name})" for n in names]
    return lines


def campaign_summaries(stage: str, summary=run_summary) -> list[dict]:
    """``summary`` (`run_summary`, or `long_summary`) of every committed run of
    ``stage`` with its best policy's lap re-driven (`policy_lap`), ordered by car,
    skid factor and seed."""
    from a4wd_jax.cars import KINDS

    base = RESULTS / stage
    dirs = sorted(p for p in base.glob("*") if p.is_dir()) if base.exists() else []
    runs = []
    for d in dirs:
        r = summary(d)
        best = policy_lap(d, "best")
        r.update(
            dir=d,
            machine=chunk_machines(d),
            best_now=best and best["laps"][0],
            best_robust=best and best.get("evaluation"),
        )
        runs.append(r)
    runs.sort(key=lambda r: (KINDS.index(r["car"]), r["skid_factor"], r["seed"]))
    return runs


def summarize_campaign(
    figure: Path | None = FIGURE,
    stage: str = "campaign",
    lap_out: Path = LAP_FIGURES,
    setting_note: str = "the `cpu` preset's default, chosen in §1",
) -> str:
    """A campaign's section of RESULTS.md (``stage``: ``campaign`` or
    ``campaign2``). Evaluates every run's best policy whose cached lap is missing
    or stale (`policy_lap`: this writes ``evaluation/best/`` into the run's export)
    and, with ``figure``, draws the learning curves."""
    from a4wd_jax.config import preset

    runs = campaign_summaries(stage)
    if not runs:
        return "No run of this stage is committed yet."
    cpu = preset("cpu")
    ev = campaign_evidence(runs, cpu.policy_dist, cpu.normalize_obs)
    setting = cpu.policy_dist + (" + obs norm" if cpu.normalize_obs else "")
    lines = [
        f"Setting: `{setting}` ({setting_note}).",
        "",
        "### Runs",
        "",
        *campaign_runs_table(runs),
        "",
        "### Per car (the complete runs of seeds 0-2, skid factor 0): median [min, max]"
        " (runs with a value)",
        "",
        *campaign_car_table(ev.by_car),
        "",
        "### The study's findings, measured",
        "",
        *findings_table(ev.laps),
        "",
        *findings_lines(ev),
        "",
        "### Torque vectoring against the references",
        "",
        *torque_vectoring_lines(ev),
        "",
        "### Targets",
        "",
        *targets_lines(ev),
    ]
    if figure is not None:
        from a4wd_jax.report import fig_seed_curves

        bands = seed_bands({c: [r["dir"] for r in rs] for c, rs in ev.by_car.items()})
        fig_seed_curves(bands, figure, reference_laps(list(ev.by_car)))
        rel = os.path.relpath(figure, REPO / "experiments")
        lines += ["", f"![learning curves: median and range over seeds]({rel})"]
        lines += ["", *lap_figures(ev, lap_out)]
    return "\n".join(lines)


CAMPAIGN2_FIGURE = REPO / "docs" / "results" / "campaign2_learning_curves.png"
CAMPAIGN2_LAP_FIGURES = REPO / "docs" / "results" / "campaign2"


def campaign_comparison(old: list[dict], new: list[dict]) -> list[str]:
    """Per car, the two campaigns' complete runs of seeds 0-2 (skid 0) side by side:
    median [min, max] (count) of the best deterministic lap, and the car's QSS lap."""
    lines = [
        "| car | campaign (§3, 128-128) best det. lap [s] | campaign2 (256-256) best "
        "det. lap [s] | QSS standing lap [s] |",
        "| --- | --- | --- | --- |",
    ]
    for car in QSS_STANDING:
        old_laps = [r["best_lap"] for r in _complete_seeds(old, car)]
        new_laps = [r["best_lap"] for r in _complete_seeds(new, car)]
        lines.append(
            f"| {car} | {_median_range(old_laps)} | {_median_range(new_laps)} | "
            f"{QSS_STANDING[car]:.2f} |"
        )
    return lines


def _complete_seeds(runs: list[dict], car: str) -> list[dict]:
    """``car``'s complete runs of the campaign seeds 0-2 on the default tyre."""
    return [
        r
        for r in runs
        if r["car"] == car
        and r["skid_factor"] == 0
        and r["seed"] in CAMPAIGN_SEEDS
        and _complete(r)
    ]


QSS_MARGIN = 0.06  # issue 22: the best lap within 6 % of the car's QSS standing lap


def within_qss_lines(new: list[dict]) -> list[str]:
    """§5's question, as written before its runs: per car, the median over the
    complete runs of seeds 0-2 (skid 0) of the best deterministic lap (a run
    without one infinitely slow, as in finding 1), its ratio to the car's QSS
    standing lap and whether it is within ``QSS_MARGIN`` of it; final only when all
    three seeds' runs are complete, provisional before."""
    lines = [
        "| car | complete runs | median best det. lap [s] | / QSS | target [s] | "
        "within 6 % of QSS |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for car, qss in QSS_STANDING.items():
        done = _complete_seeds(new, car)
        target = (1 + QSS_MARGIN) * qss
        if not done:
            lines.append(f"| {car} | 0 of 3 | - | - | <= {target:.2f} | - |")
            continue
        lap = statistics.median([_lap_or_inf(r) for r in done])
        ratio = f"{lap / qss:.3f}" if math.isfinite(lap) else "-"
        shown = f"{lap:.2f}" if math.isfinite(lap) else "none"
        word = "met" if lap <= target else "missed"
        final = len(done) == len(CAMPAIGN_SEEDS)
        word = f"**{word}**" if final else f"*provisionally {word}*"
        lines.append(
            f"| {car} | {len(done)} of {len(CAMPAIGN_SEEDS)} | {shown} | {ratio} | "
            f"<= {target:.2f} | {word} |"
        )
    return lines


def summarize_campaign2(figure: Path | None = CAMPAIGN2_FIGURE) -> str:
    """RESULTS.md §5: the new campaign's section and the two campaigns side by side."""
    new = campaign_summaries("campaign2")
    section = summarize_campaign(
        figure,
        "campaign2",
        CAMPAIGN2_LAP_FIGURES,
        "the `cpu` preset's default; network 256-256 (+256), chosen in §4",
    )
    if not new:
        return section
    old = campaign_summaries("campaign")
    head = ["### Beside the first campaign (complete runs only)", ""]
    question = [
        "### Within 6 % of each car's QSS lap? (complete runs of seeds 0-2)",
        "",
        *within_qss_lines(new),
    ]
    return "\n".join(
        [*head, *campaign_comparison(old, new), "", *question, "", section]
    )


# ------------------------------------------------------------------------------------
# The long runs' summary (RESULTS.md §5, stage ``long``)

LONG_FIGURE = REPO / "docs" / "results" / "long_learning_curves.png"
LAP_KEY = "lap_time"  # an evaluation's lap from the centre line (when finished)
# Its median of 5 offset laps (finite when most finished): what a run's best policy
# is chosen by (`a4wd_jax.train.evaluation_step`).
MEDIAN_KEY = "lap_time_median"
LONG_MILESTONES = (100_000_000, 200_000_000, 300_000_000, 400_000_000, 500_000_000)


def reached_at(rows: list[dict], milestone: int) -> int | None:
    """The env steps of a run's first iteration at or past ``milestone`` (a budget
    of ``milestone`` ends there, as the ``campaign2`` runs did at 100 M), or None
    when the run has not got that far."""
    return next(
        (s for r in rows if (s := int(float(r["env_steps"]))) >= milestone), None
    )


def best_eval_by(evals: list[dict], steps: int | float | None, key: str = LAP_KEY):
    """The evaluation with the fastest ``key`` among those at or before ``steps``
    (the earliest on a tie), None when there is none (or ``steps`` is None).

    ``LAP_KEY`` counts finished laps only; ``MEDIAN_KEY`` counts every finite
    median, as training does when it keeps its best policy (an evaluation whose
    centre-line lap failed may still have the best median).
    """

    def counts(e):
        if steps is None or e["env_steps"] > steps:
            return False
        if key == LAP_KEY and not e.get("finished"):
            return False
        return math.isfinite(_num(e.get(key)))

    return min(filter(counts, evals), key=lambda e: _num(e[key]), default=None)


def best_by(evals: list[dict], steps: int | float | None, key: str = LAP_KEY) -> float:
    """:func:`best_eval_by`'s value of ``key``, NaN when there is none."""
    e = best_eval_by(evals, steps, key)
    return math.nan if e is None else _num(e[key])


def _best_pair(evals: list[dict], steps) -> dict:
    """{"lap": best lap, "median": best median} up to ``steps``, each on its own
    (they may come from different evaluations)."""
    return dict(lap=best_by(evals, steps), median=best_by(evals, steps, MEDIAN_KEY))


def long_summary(run_dir: Path) -> dict:
    """One long run: `run_summary` plus ``by``, milestone -> ``{"at": env steps it
    was reached at, "lap": best lap, "median": best median}`` for each of
    :data:`LONG_MILESTONES` (None where not reached yet), and ``so_far``: the best
    lap and the best median of the whole run with their env steps.

    Raises:
      ValueError: the run's metrics.csv records no iteration.
    """
    evals, rows = _evals(run_dir), _metrics(run_dir)
    if not rows:
        raise ValueError(f"{run_dir / rundir.METRICS}: no iteration recorded")
    r = run_summary(run_dir)
    by = {}
    for m in LONG_MILESTONES:
        at = reached_at(rows, m)
        by[m] = None if at is None else dict(at=at, **_best_pair(evals, at))
    lap, med = (best_eval_by(evals, math.inf, k) for k in (LAP_KEY, MEDIAN_KEY))
    so_far = dict(
        lap=math.nan if lap is None else _num(lap[LAP_KEY]),
        lap_steps=None if lap is None else lap["env_steps"],
        median=math.nan if med is None else _num(med[MEDIAN_KEY]),
        median_steps=None if med is None else med["env_steps"],
    )
    r.update(evals=evals, by=by, so_far=so_far)
    return r


def _lap_pair(lap: float, median: float) -> str:
    """'85.05 (85.17)': a best lap and (a best median); '-' for neither."""
    if not (math.isfinite(lap) or math.isfinite(median)):
        return "-"
    return f"{_fmt(lap)} ({_fmt(median)})"


def _robust_cell(robust: dict | None) -> str:
    """'85.10 (5/5)': a re-driven policy's median of its offset laps (finished of
    all)."""
    robust = robust or {}
    count = len(robust.get("laps", ()))
    done = round(_num(robust.get("finish_rate")) * count) if count else None
    return (
        f"{_fmt(_num(robust.get(MEDIAN_KEY)))} "
        f"({'-' if done is None else f'{done}/{count}'})"
    )


def long_table(runs: list[dict]) -> list[str]:
    """Per long run: its best deterministic lap (and best median of 5 offset laps)
    by each milestone it reached, the best so far and the change since 100 M, and
    its best policy re-driven now (``best_robust``)."""
    heads = [f"by {m / 1e6:.0f} M" for m in LONG_MILESTONES]
    lines = [
        "| car | seed | env steps | "
        + " | ".join(heads)
        + " | best det. lap so far (at) | best median so far (at) | since 100 M [s] | "
        "best policy's median of 5 offset laps now [s] (finished) | machine |",
        "|" + " --- |" * (len(heads) + 8),
    ]
    for r in runs:
        cells = [
            _lap_pair(v["lap"], v["median"]) if v else "-" for v in r["by"].values()
        ]
        first, now = r["by"][LONG_MILESTONES[0]], r["so_far"]
        gain = [now[k] - first[k] if first else math.nan for k in ("lap", "median")]
        lines.append(
            f"| {r['car']} | {r['seed']} | "
            f"{r['env_steps'] / 1e6:.1f} / {r['budget'] / 1e6:.0f} M | "
            + " | ".join(cells)
            + f" | {_fmt(now['lap'])} ({_millions(now['lap_steps'])}) | "
            f"{_fmt(now['median'])} ({_millions(now['median_steps'])}) | "
            f"{_fmt(gain[0], '+.2f')} ({_fmt(gain[1], '+.2f')}) | "
            f"{_robust_cell(r.get('best_robust'))} | {r['machine']} |"
        )
    return lines


def _lap_diff(lap_a: float, lap_p: float) -> str:
    """'+3.31 s (passive faster)': the active car's lap minus the passive car's (to
    the millisecond below 0.01 s, so that the sign the words give shows)."""
    if not (math.isfinite(lap_a) and math.isfinite(lap_p)):
        return "not both lapped"
    d = lap_a - lap_p
    who = "active" if d < 0 else "passive" if d > 0 else "neither"
    return f"{d:+.{3 if abs(d) < 0.01 else 2}f} s ({who} faster)"


def _order_line(label: str, best_a: dict, best_p: dict) -> str:
    """One line of :func:`long_order_lines` (``best_*``: `_best_pair`)."""
    return (
        f"- {label}: active - passive best det. lap "
        f"{_lap_diff(best_a['lap'], best_p['lap'])}; best median of 5 offset laps "
        f"{_lap_diff(best_a['median'], best_p['median'])}"
    )


def long_order_lines(runs: list[dict]) -> list[str]:
    """Whether the order of the active and the passive car changes with budget: at
    each milestone both runs reached (each at its own first iteration past it,
    named when the two differ) and at the furthest env step both reached (left out
    where a milestone line says the same), the active car's best deterministic lap
    minus the passive car's (negative: active faster). Provisional until both
    runs are complete."""
    cars = {r["car"]: r for r in runs if r["seed"] == LONG_SEED}
    if not all(c in cars for c in LONG_CARS):
        return ["The order of the cars: waits for both long runs."]
    a, p = (cars[c] for c in LONG_CARS)
    both = min(a["env_steps"], p["env_steps"])
    lines, said = [], False
    for m in LONG_MILESTONES:
        ba, bp = a["by"][m], p["by"][m]
        if not (ba and bp):
            continue
        label = f"by {m / 1e6:.0f} M"
        if ba["at"] != bp["at"]:
            label += (
                f" (active at {_millions(ba['at'])}, passive at {_millions(bp['at'])})"
            )
        lines.append(_order_line(label, ba, bp))
        said = said or ba["at"] == bp["at"] == both
    if not said:
        furthest = (_best_pair(r["evals"], both) for r in (a, p))
        label = f"by {both / 1e6:.1f} M (the furthest both have reached)"
        lines.append(_order_line(label, *furthest))
    final = all(r["env_steps"] >= r["budget"] for r in (a, p))
    state = "final (both runs complete)" if final else "provisional (runs training)"
    return [f"The order of the cars, {state}:", "", *lines]


def summarize_long(figure: Path | None = LONG_FIGURE) -> str:
    """The long runs' part of RESULTS.md §5: their table, the order of the cars
    against budget and, with ``figure``, their learning curves with each car's QSS
    and classical-controller laps. Re-drives each run's best policy when its
    cached lap is missing or stale (`policy_lap`)."""
    runs = campaign_summaries("long", long_summary)
    if not runs:
        return "No long run is committed yet."
    lines = [
        "Best deterministic lap [s] from the centre line and, in brackets, the best "
        "median of 5 offset laps (what training keeps a run's best policy by), each "
        "the best on its own (they may come from different evaluations) among the "
        "training-time evaluations up to each milestone; a milestone is the run's "
        "first iteration at or past it, so `by 100 M` is the `campaign2` run's own "
        "result. `since 100 M`: best so far minus best by 100 M.",
        "",
        *long_table(runs),
        "",
        *long_order_lines(runs),
    ]
    if figure is not None:
        from a4wd_jax.report import fig_seed_curves

        bands = seed_bands({r["car"]: [r["dir"]] for r in runs})
        fig_seed_curves(
            bands,
            figure,
            reference_laps([r["car"] for r in runs]),
            title="one run per car (seed 0): each deterministic evaluation's lap from "
            "the centre line (dots; the line breaks where a lap did not finish);\n"
            "the best policy is kept by the median of 5 offset laps (not drawn)",
            marks={"end of campaign2 (100 M)": CAMPAIGN2_BUDGET},
        )
        rel = os.path.relpath(figure, REPO / "experiments")
        lines += ["", f"![the long runs' deterministic laps against env steps]({rel})"]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------
# The levers stage's summary (RESULTS.md §4)

TORQUES = ("FL", "FR", "RL", "RR")


def lever_summary(run_dir: Path) -> dict:
    """One levers run: its best median deterministic lap and what RESULTS.md §4
    reports beside it."""
    evals, rows = _evals(run_dir), _metrics(run_dir)
    config = json.loads((run_dir / rundir.CONFIG).read_text())
    medians = [e for e in evals if _num(e.get("lap_time_median")) < math.inf]
    best = min(medians, key=lambda e: e["lap_time_median"]) if medians else None
    last = rows[-1] if rows else {}
    car = config["car"]
    torques = [_num(last.get(f"policy_std_{w}")) for w in TORQUES]
    first = medians[0] if medians else None
    summary = run_summary(run_dir) if rows else {}
    minutes = math.nan
    if first and rows:
        row = next((r for r in rows if int(r["env_steps"]) >= first["env_steps"]), None)
        clock = summary.get("wall_minutes", math.nan)
        total = int(rows[-1]["env_steps"]) or 1
        minutes = clock * int(row["env_steps"]) / total if row else math.nan
    lap = best["lap_time_median"] if best else math.inf
    return {
        "name": run_dir.name,
        "option": run_dir.name.split("_")[0],
        "car": car,
        "seed": config["seed"],
        "env_steps": int(last.get("env_steps", 0)),
        "budget": config["total_steps"],
        "best_median": lap,
        "ratio": lap / QSS_STANDING[car],
        "best_at": best["env_steps"] if best else None,
        "finish_rate": best["finish_rate"] if best else math.nan,
        "spread": _num(best.get("lap_spread")) if best else math.nan,
        "sampled_gap": _num(best.get("sampled_gap")) if best else math.nan,
        "max_distance": max((e["distance"] for e in evals), default=math.nan),
        "torque_std": statistics.mean(torques) if car == "active" else math.nan,
        "steer_std": _num(last.get("policy_std_steer")),
        "first_median_steps": first["env_steps"] if first else None,
        "first_median_minutes": minutes,
    }


def lever_score(runs: list[dict]) -> tuple:
    """RESULTS.md §4's criterion (smaller is better): the median ratio of best median
    lap to QSS lap, then more runs with a median lap, then the furthest distance."""
    return _median_then_count_then_distance(runs, "ratio")


def summarize_levers() -> str:
    base = RESULTS / "levers"
    runs = [lever_summary(p) for p in sorted(base.glob("*")) if p.is_dir()]
    lines = [
        "| option | car | seed | env steps | best median lap [s] | / QSS | at step | "
        "finish rate | spread [s] | sampled gap | max distance [m] | torque std | "
        "steer std | first median lap at |",
        "|" + " --- |" * 14,
    ]
    options: dict[str, list[dict]] = {}
    for r in runs:
        options.setdefault(r["option"], []).append(r)
        lines.append(
            f"| {r['option']} | {r['car']} | {r['seed']} | "
            f"{r['env_steps'] / 1e6:.1f} / {r['budget'] / 1e6:.0f} M | "
            f"{_fmt(r['best_median'])} | {_fmt(r['ratio'], '.3f')} | "
            f"{_millions(r['best_at'])} | {_fmt(r['finish_rate'], '.1f')} | "
            f"{_fmt(r['spread'])} | {_fmt(r['sampled_gap'], '+.3f')} | "
            f"{_fmt(r['max_distance'], '.0f')} | {_fmt(r['torque_std'], '.3f')} | "
            f"{_fmt(r['steer_std'], '.3f')} | "
            f"{_at(r['first_median_steps'], r['first_median_minutes'])} |"
        )
    lines += [
        "",
        "| option | runs | complete | median best lap / QSS | runs with a median lap | "
        "median max distance [m] | rank |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    want = len(LEVERS_SEEDS) * len(LEVERS_CARS)

    def complete(rs):
        return sum(r["env_steps"] >= r["budget"] for r in rs)

    # Ranked only once every option of the stage has its complete runs.
    done = set(options) >= set(LEVERS) and all(
        complete(options[o]) == want for o in LEVERS
    )
    ranked = sorted(options.items(), key=lambda kv: lever_score(kv[1]))
    for rank, (opt, rs) in enumerate(ranked, start=1):
        sc = lever_score(rs)
        lines.append(
            f"| {opt} | {len(rs)} | {complete(rs)} | {_fmt(sc[0], '.3f')} | {-sc[1]} | "
            f"{_fmt(-sc[2], '.0f')} | {rank if done else 'partial'} |"
        )
    return "\n".join(lines)


LEVERS_BEGIN, LEVERS_END = "<!-- levers:begin -->", "<!-- levers:end -->"
BEGIN, END = "<!-- select:begin -->", "<!-- select:end -->"


CAMPAIGN_BEGIN, CAMPAIGN_END = "<!-- campaign:begin -->", "<!-- campaign:end -->"
CAMPAIGN2_BEGIN = "<!-- campaign2:begin -->"
CAMPAIGN2_END = "<!-- campaign2:end -->"
LONG_BEGIN, LONG_END = "<!-- long:begin -->", "<!-- long:end -->"


def write_results(table: str, begin: str = BEGIN, end: str = END) -> None:
    """Replace a generated part of RESULTS.md (between its two markers)."""
    path = REPO / "experiments" / "RESULTS.md"
    text = path.read_text()
    if begin not in text or end not in text:
        raise SystemExit(f"{path}: the markers {begin} / {end} are missing")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(f"{head}{begin}\n{table}\n{end}{tail}")
    tmp.replace(path)


# ------------------------------------------------------------------------------------
# Command line


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "stage",
        choices=["select", "campaign", "levers", "campaign2", "long", "summarize"],
    )
    p.add_argument(
        "--worker",
        default="0/1",
        help="I/N: train only every N-th run from the I-th (one process per core)",
    )
    p.add_argument(
        "--options", default="", help="levers: options, comma-separated (default all)"
    )
    p.add_argument("--budget", type=int, help="env steps per run")
    p.add_argument("--dist", help="campaign's policy_dist (default: the cpu preset's)")
    p.add_argument(
        "--norm",
        action=argparse.BooleanOptionalAction,
        help="campaign: normalize_obs (default: the cpu preset's)",
    )
    p.add_argument(
        "--cars",
        default="active,passive,fixed_split",
        help="campaign's cars, comma-separated (default all three)",
    )
    p.add_argument("--only", default="", help="runs whose name starts with this")
    p.add_argument("--minutes", type=float, default=math.inf, help="wall-time limit")
    p.add_argument("--list", action="store_true", help="list the runs and stop")
    p.add_argument(
        "--write", action="store_true", help="summarize: update experiments/RESULTS.md"
    )
    args = p.parse_args(argv)
    from a4wd_jax import xla_cache

    if args.stage == "summarize":
        pin_eval_isa()
    xla_cache.enable()
    if args.stage == "summarize":
        table = summarize_select()
        print(table)
        campaign = summarize_campaign(FIGURE if args.write else None)
        print(campaign)
        levers = summarize_levers()
        print(levers)
        campaign2 = summarize_campaign2(CAMPAIGN2_FIGURE if args.write else None)
        print(campaign2)
        long = summarize_long(LONG_FIGURE if args.write else None)
        print(long)
        if args.write:
            write_results(table)
            write_results(campaign, CAMPAIGN_BEGIN, CAMPAIGN_END)
            write_results(levers, LEVERS_BEGIN, LEVERS_END)
            write_results(campaign2, CAMPAIGN2_BEGIN, CAMPAIGN2_END)
            write_results(long, LONG_BEGIN, LONG_END)
        return 0
    if args.stage == "select":
        runs = select_runs(args.budget or 20_000_000)
    elif args.stage == "long":
        runs = long_runs(args.budget or LONG_BUDGET)
    elif args.stage == "levers":
        options = [o for o in args.options.split(",") if o] or None
        unknown = [o for o in options or () if o not in LEVERS]
        if unknown:
            p.error(f"--options: unknown {unknown}: expected some of {list(LEVERS)}")
        runs = levers_runs(args.budget or LEVERS_BUDGET, options)
    else:
        cars = [c for c in args.cars.split(",") if c]
        from a4wd_jax.cars import KINDS

        unknown = [c for c in cars if c not in KINDS]
        if unknown:
            p.error(f"--cars: unknown car(s) {unknown}: expected some of {list(KINDS)}")
        if args.stage == "campaign2":
            runs = campaign2_runs(args.budget or CAMPAIGN2_BUDGET, cars)
        else:
            from a4wd_jax.config import preset

            base = preset("cpu")
            dist = args.dist or base.policy_dist
            norm = base.normalize_obs if args.norm is None else args.norm
            runs = campaign_runs(args.budget or 100_000_000, dist, norm, cars)
    runs = [r for r in runs if r.name.startswith(args.only)]
    try:
        worker, workers = (int(x) for x in args.worker.split("/"))
        if not 0 <= worker < workers:
            raise ValueError
    except ValueError:
        p.error(f"--worker expects I/N with 0 <= I < N, got {args.worker!r}")
    runs = runs[worker::workers]
    if args.list:
        for r in runs:
            done = max(steps_done(RUNS / r.stage / r.name), exported_steps(r))
            print(f"{r.name}: {done / 1e6:.1f} / {r.overrides['total_steps'] / 1e6} M")
        return 0
    deadline = time.time() + args.minutes * 60.0
    for r in runs:
        if time.time() >= deadline:
            print("time limit reached; call again to continue")
            return 0
        print(f"== {r.stage}/{r.name}", flush=True)
        try:
            complete = train_run(r, deadline)
        except NotStartableError as e:
            print(f"   not started: {e}", flush=True)
            continue
        interrupted = not complete and time.time() < deadline
        done = max(steps_done(RUNS / r.stage / r.name), exported_steps(r))
        print(
            f"   {done / 1e6:.1f} M env steps, "
            f"{'complete' if complete else 'to be continued'}",
            flush=True,
        )
        if interrupted:  # Ctrl-C (the trainer saved a checkpoint): stop here
            return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
