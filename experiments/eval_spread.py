"""How many offset laps an evaluation needs: ``python experiments/eval_spread.py``.

A deterministic lap is chaotic in the simulator's last bits (an ulp-level change of the
lidar turned two committed best policies from laps into crashes). The trainer's
evaluation therefore drives ``eval_laps`` deterministic laps from standing starts
offset laterally by up to ``eval_offset`` (1 mm) and ranks policies by their median
(:meth:`a4wd_jax.policy_eval.PolicyEvaluator.evaluate_policy`). This script drives
``--laps`` (default 9) such laps of every committed campaign best policy and
prints, per policy, the finished share, the median, the spread (max - min of
finished laps) and the standard deviation; then, per K, the largest standard error
of a K-lap median (``1.2533 sigma / sqrt(K)``, the median of a normal sample) over
the policies, which is what the choice of K reads. Writes ``--out`` (JSON) with
every lap.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import time
from pathlib import Path

from a4wd_jax import evaluate, rundir, xla_cache
from a4wd_jax.policy_eval import PolicyEvaluator

REPO = Path(__file__).resolve().parents[1]


def spread(run_dir: Path, laps: int, offset: float) -> dict:
    evaluator, params, stats, meta, label = evaluate.restore(run_dir, "best")
    config = dataclasses.replace(
        evaluator.config, eval_laps=laps, eval_offset=offset, eval_sampled_laps=0
    )
    evaluator = PolicyEvaluator.for_config(config)
    steps = int(meta.get("env_steps", 0))
    s = evaluator.evaluate_policy(params, stats, env_steps=steps)
    s = s["summary"]
    times = [lap["lap_time"] for lap in s["laps"] if lap["finished"]]
    return {
        "run": run_dir.name,
        "laps": s["laps"],
        "finish_rate": s["finish_rate"],
        "median": s["lap_time_median"],
        "spread": s["lap_spread"],
        "std": statistics.stdev(times) if len(times) > 1 else math.nan,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--laps", type=int, default=9)
    p.add_argument("--offset", type=float, default=0.001, help="[m]")
    p.add_argument("--runs", default=str(REPO / "experiments/results/campaign"))
    p.add_argument("--out", default=str(REPO / "experiments/results/eval_spread.json"))
    args = p.parse_args()
    xla_cache.enable()
    rows = []
    for run_dir in sorted(Path(args.runs).iterdir()):
        if not (run_dir / rundir.BEST_POLICY).exists():
            continue
        t0 = time.time()
        r = spread(run_dir, args.laps, args.offset)
        rows.append(r)
        print(
            f"{r['run']:45s} finished {r['finish_rate']:.2f}  median "
            f"{r['median']:.2f} s  spread {r['spread']:.2f} s  std {r['std']:.3f} s "
            f"({time.time() - t0:.0f} s)",
            flush=True,
        )
    sig = [r["std"] for r in rows if math.isfinite(r["std"])]
    for k in (1, 3, 5, 7, 9):
        se = max(1.2533 * x / math.sqrt(k) for x in sig) if sig else math.nan
        print(f"K = {k}: largest standard error of the median {se:.3f} s")
    Path(args.out).write_text(json.dumps(rows, indent=2, allow_nan=True) + "\n")


if __name__ == "__main__":
    main()
