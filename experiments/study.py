"""The study's runs, resumable over many sessions: ``python experiments/study.py``.

Two stages (see ``experiments/RESULTS.md``, which states the selection criterion
before any run):

* ``select``: the action distribution and observation normalisation of the ``cpu``
  preset, chosen on the active and the passive car with seeds 0 and 1 at one env-step
  budget (``--budget``, default 20 M): ``clipped_gaussian`` (SB3), ``tanh_gaussian``,
  ``beta``, each without and with observation normalisation.
* ``campaign``: every car (``--cars``, default all three: active, passive and the
  fixed split, SPEC §7-8) with seeds 0, 1, 2 at the campaign budget (default 100 M),
  plus one run per car with the tyre skid factor 0.3 (SPEC §3), with the setting
  ``select`` chose (``--dist``, ``--norm``).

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
import csv
import dataclasses
import json
import math
import shutil
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RUNS = REPO / "runs" / "study"
RESULTS = REPO / "experiments" / "results"
KEEP = (
    "config.json",
    "metrics.csv",
    "evals/summary.jsonl",
    "best_policy.msgpack",
    "policy.msgpack",
)
DISTS = ("clipped_gaussian", "tanh_gaussian", "beta")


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
            car=car, seed=seed, policy_dist=dist, normalize_obs=norm, total_steps=budget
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


# What a run that is not complete also exports, so that another machine (a later
# session) resumes it: the checkpoint and the files a resume reads besides KEEP.
RESUME = ("run.json", "checkpoint.msgpack", "best_policy.checkpoint.msgpack")


def export(run: Run, complete: bool = False) -> Path:
    """Copy the run's small results into experiments/results/<stage>/<name>.

    An incomplete run also exports its checkpoint (RESUME); a complete one drops it.
    """
    src, dst = RUNS / run.stage / run.name, RESULTS / run.stage / run.name
    for rel in KEEP + RESUME:
        if rel in RESUME and complete:
            (dst / rel).unlink(missing_ok=True)
        elif (src / rel).exists():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            tmp = dst / (rel + ".tmp")
            shutil.copyfile(src / rel, tmp)
            tmp.replace(dst / rel)
    return dst


def restore(run: Run) -> bool:
    """Rebuild a lost run directory from its export's checkpoint; True if it did."""
    src, dst = RESULTS / run.stage / run.name, RUNS / run.stage / run.name
    if dst.exists() or not (src / "checkpoint.msgpack").exists():
        return False
    tmp = dst.with_name(dst.name + ".restoring")
    shutil.rmtree(tmp, ignore_errors=True)
    for rel in KEEP + RESUME:
        if (src / rel).exists():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / rel, tmp / rel)
    tmp.replace(dst)
    print(f"   restored {dst} from {src}", flush=True)
    return True


def steps_done(run_dir: Path) -> int:
    from a4wd_jax.checkpoint import checkpoint_meta

    meta = checkpoint_meta(run_dir) if run_dir.is_dir() else None
    return 0 if meta is None else int(meta["env_steps"])


def exported_steps(run: Run) -> int:
    """Env steps of the run's committed export (its metrics.csv's last row), or 0.

    Run directories live under runs/ (not committed) and are lost with the machine;
    a run whose export already reaches its budget is complete and is not trained
    again.
    """
    path = RESULTS / run.stage / run.name / "metrics.csv"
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
    restore(run)
    resume = RunDir(run_dir).has_checkpoint()
    if not resume and exported_steps(run) >= config.total_steps:
        return True  # complete in the committed export
    if run_dir.exists() and not resume:
        # Stopped before its first checkpoint: nothing to continue, start afresh.
        shutil.rmtree(run_dir)
    if resume:
        saved = cfg.TrainConfig.from_json((run_dir / "config.json").read_text())
        if saved != config:
            raise SystemExit(f"{run_dir}: its config.json differs from the study's")
        if steps_done(run_dir) >= config.total_steps:
            export(run, complete=True)
            return True
    trainer = train.Trainer(config)
    remaining = deadline - time.time()
    if remaining <= 0:
        return False
    # One compiled call is one iteration; stop_after_iterations bounds the chunk by
    # the iterations that fit the time left at the last measured rate (a first guess
    # of 20,000 env steps/s before any rate is known).
    rate = _rate(run_dir) or 20_000.0
    calls = None
    if math.isfinite(remaining):
        calls = max(1, int(remaining * rate / config.batch_size))
    train.train(
        config,
        run_dir,
        resume=resume,
        progress=False,
        stop_after_iterations=calls,
        trainer=trainer,
    )
    complete = steps_done(run_dir) >= config.total_steps
    export(run, complete=complete)
    return complete


def _rate(run_dir: Path) -> float | None:
    path = run_dir / "metrics.csv"
    if not path.exists():
        return None
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    rates = [float(r["env_steps_per_s"]) for r in rows[-20:] if r["env_steps_per_s"]]
    return statistics.median(rates) if rates else None


# ------------------------------------------------------------------------------------
# Summaries (from the committed results only)


def _evals(run_dir: Path) -> list[dict]:
    path = run_dir / "evals" / "summary.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _metrics(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.csv"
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
    config = json.loads((run_dir / "config.json").read_text())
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
    laps = [r["best_lap"] if math.isfinite(r["best_lap"]) else math.inf for r in runs]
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


BEGIN, END = "<!-- select:begin -->", "<!-- select:end -->"


def write_results(table: str) -> None:
    """Replace the selection tables of RESULTS.md (between its two markers)."""
    path = REPO / "experiments" / "RESULTS.md"
    text = path.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{path}: the markers {BEGIN} / {END} are missing")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    path.write_text(f"{head}{BEGIN}\n{table}\n{END}{tail}")


# ------------------------------------------------------------------------------------
# Command line


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("stage", choices=["select", "campaign", "summarize"])
    p.add_argument("--budget", type=int, help="env steps per run")
    p.add_argument("--dist", default="clipped_gaussian", help="campaign's policy_dist")
    p.add_argument("--norm", action="store_true", help="campaign: normalize_obs")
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
    if args.stage == "summarize":
        table = summarize_select()
        print(table)
        if args.write:
            write_results(table)
        return 0
    if args.stage == "select":
        runs = select_runs(args.budget or 20_000_000)
    else:
        cars = [c for c in args.cars.split(",") if c]
        from a4wd_jax.cars import KINDS

        unknown = [c for c in cars if c not in KINDS]
        if unknown:
            p.error(f"--cars: unknown car(s) {unknown}: expected some of {list(KINDS)}")
        runs = campaign_runs(args.budget or 100_000_000, args.dist, args.norm, cars)
    runs = [r for r in runs if r.name.startswith(args.only)]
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
        complete = train_run(r, deadline)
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
