"""Deterministic laps of a trained policy: ``python -m a4wd_jax.evaluate RUN_DIR``.

Restores the parameters of a run's checkpoint with the run's own configuration
(``config.json``), drives ``--laps`` episodes with the deterministic action (the mean
of the policy's Gaussian, SPEC §1) and writes to ``--out`` (default
``RUN_DIR/evaluation``):

* ``lap_{i}.npz``: the full telemetry of lap ``i`` (SPEC §4.2, every agent step that
  counts; per-wheel arrays ``[T, 4]`` in the order FL, FR, RL, RR);
* ``summary.json``: per lap: finished, lap time [s], distance [m], termination reason,
  steps, top speed [m/s], peak combined g; plus the run, checkpoint and env steps.

Lap ``i`` resets the env with key ``PRNGKey(i)``: with the standing start the laps are
identical (the policy and the physics are deterministic); with ``start="random"`` each
lap starts elsewhere.

The training run keeps one checkpoint (``checkpoint.npz``, the latest); ``--checkpoint
DIR`` reads ``DIR/checkpoint.npz`` instead (e.g. a copy kept from an earlier step).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

from a4wd_jax import analysis
from a4wd_jax.config import TrainConfig


def load_config(run_dir: Path) -> TrainConfig:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    return TrainConfig.from_json(path.read_text())


def restore(run_dir: Path, checkpoint: str = "latest"):
    """(trainer, params, checkpoint metadata) of a run directory.

    The training-state template comes from ``jax.eval_shape`` of the trainer's
    ``init`` (shapes and dtypes only), so no env batch is built or staggered.
    """
    from a4wd_jax import train

    run_dir = Path(run_dir)
    config = load_config(run_dir)
    trainer = train.Trainer(config)
    ckpt_dir = run_dir if checkpoint == "latest" else Path(checkpoint)
    if not (ckpt_dir / "checkpoint.npz").exists():
        raise FileNotFoundError(
            f"no checkpoint.npz in {ckpt_dir} (--checkpoint takes 'latest' or a "
            "folder holding checkpoint.npz and checkpoint.json)"
        )
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    shapes = jax.eval_shape(trainer._init_state, jax.random.PRNGKey(config.seed))
    template = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), shapes
    )
    ts, meta = train.load_checkpoint(ckpt_dir, template)
    return trainer, ts.params, meta


def evaluate(
    run_dir: str | Path,
    checkpoint: str = "latest",
    laps: int = 1,
    out: str | Path | None = None,
) -> dict:
    """Drive ``laps`` deterministic laps, write telemetry and summary; return it."""
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "evaluation"
    out.mkdir(parents=True, exist_ok=True)
    trainer, params, meta = restore(run_dir, checkpoint)
    rows = []
    for i in range(laps):
        lap = trainer.evaluate(params, seed=i)
        tel = lap["telemetry"]
        path = out / f"lap_{i}.npz"
        np.savez_compressed(path, **tel)
        stats = analysis.lap_summary(tel) if tel["time"].size else {}
        rows.append(
            {
                "lap": i,
                "file": path.name,
                **lap["summary"],
                "top_speed": stats.get("top_speed", float("nan")),
                "peak_combined_g": stats.get("peak_combined_g", float("nan")),
            }
        )
    summary = {
        "run_dir": str(run_dir),
        "checkpoint": checkpoint,
        "car": trainer.config.car,
        "track": trainer.config.track,
        "env_steps": int(meta.get("env_steps", -1)),
        "iteration": int(meta.get("iteration", -1)),
        "laps": rows,
    }
    (out / "summary.json").write_text(
        json.dumps(analysis.json_safe(summary), indent=2, allow_nan=False)
    )
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m a4wd_jax.evaluate",
        description="Drive deterministic laps with a run's checkpoint and save the "
        "telemetry (.npz) and a summary (JSON).",
    )
    p.add_argument("run_dir", help="training run directory (config.json, checkpoint)")
    p.add_argument(
        "--checkpoint",
        default="latest",
        help="'latest' (RUN_DIR/checkpoint.npz) or a folder with checkpoint.npz",
    )
    p.add_argument("--laps", type=int, default=1, help="number of laps (default 1)")
    p.add_argument("--out", help="output folder (default RUN_DIR/evaluation)")
    args = p.parse_args(argv)
    if args.laps < 1:
        p.error("--laps must be >= 1")
    try:
        summary = evaluate(args.run_dir, args.checkpoint, args.laps, args.out)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for row in summary["laps"]:
        lap = f"{row['lap_time']:.2f} s" if row["finished"] else "not finished"
        print(
            f"lap {row['lap']}: {lap}, {row['distance']:.0f} m, {row['reason']}, "
            f"top {row['top_speed'] * 3.6:.0f} km/h, "
            f"peak {row['peak_combined_g']:.2f} g"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
