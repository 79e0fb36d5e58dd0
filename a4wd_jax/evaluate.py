"""Deterministic laps of a trained policy: ``python -m a4wd_jax.evaluate RUN_DIR``.

Restores a policy of a run with the run's own configuration (``config.json``), drives
``--laps`` episodes with the deterministic action (SPEC §1: the Gaussian's mean,
clipped or squashed, or the Beta's mean; :func:`a4wd_jax.distributions.mode_action`)
and writes to ``--out`` (default ``RUN_DIR/evaluation``):

* ``lap_{i}.npz``: the full telemetry of lap ``i`` (SPEC §4.2, every agent step that
  counts; per-wheel arrays ``[T, 4]`` in the order FL, FR, RL, RR) and the car kind's
  name (``car``; :func:`a4wd_jax.analysis.load_telemetry` reads both);
* ``summary.json``: per lap: finished, lap time [s], distance [m], termination reason,
  steps, top speed [m/s], peak combined g; plus the run, checkpoint and env steps.

Evaluation drives on one device, whatever the device count of training. Lap 0 is
the unperturbed lap of the trainer's own evaluation
(:meth:`a4wd_jax.policy_eval.PolicyEvaluator.evaluate_policy`, the trainer's own
program), and the
summary's ``evaluation`` holds that evaluation's figures over the config's
``eval_laps`` deterministic laps from starts offset by up to ``eval_offset`` (1 mm)
and its ``eval_sampled_laps`` sampled laps: ``lap_time_median`` (what a run's "best"
ranks), ``finish_rate``, ``lap_spread``, ``lap_time_sampled``, ``sampled_gap``, and
every lap. A single deterministic lap is chaotic in the simulator's last bits; the
median is not. Lap ``i > 0`` resets the env with key ``PRNGKey(i)``: with the
standing start it repeats lap 0 in the single-env program (equal up to float
rounding); with ``start="random"`` each lap starts elsewhere.

``--checkpoint`` picks the policy (SPEC §6):

* ``best`` (default): ``best_policy.msgpack``, the policy of the run's fastest
  deterministic evaluation lap; a run without a finished evaluation lap falls back to
  ``latest`` and says so;
* ``latest``: ``policy.msgpack`` of the latest checkpoint (else the policy inside
  the whole training state, ``checkpoint.msgpack``; an old run's ``checkpoint.npz``
  is refused with the command that converts it);
* a path: a policy export (``.msgpack``) or a folder holding one of the above.

The best of some 200 evaluations is an optimistic estimate of a policy's lap: report
the ``latest`` lap beside it.

``python -m a4wd_jax.evaluate --controller classical --car active|passive|fixed_split
[--track NAME]`` drives the classical controller of :mod:`a4wd_jax.baselines` (race
line, QSS speed profile, torque vectoring for the active car) instead of a policy: no
run directory, the same files (default ``--out classical_CAR``), the same summary.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

from a4wd_jax import baselines, cars, lap_results, rundir, xla_cache
from a4wd_jax import checkpoint as ckpt
from a4wd_jax.config import TrainConfig
from a4wd_jax.env import make_env
from a4wd_jax.policy_eval import PolicyEvaluator


def load_config(run_dir: Path) -> TrainConfig:
    return rundir.RunDir(run_dir).config()


def _from_state_checkpoint(evaluator: PolicyEvaluator, path: Path):
    """(params, obs_stats, meta) from a whole-state checkpoint.

    Raises:
      ValueError: the first trainer's checkpoint (its leaves kept by position, which
        no template of today's training state places): convert it first.
    """
    if path.name == rundir.CHECKPOINT:
        return ckpt.policy_from_state(path, *evaluator.templates())
    raise ValueError(
        f"{path}: the first trainer's checkpoint (leaves by position) cannot be read "
        f"by this code; convert it with `python experiments/convert_checkpoints.py "
        f"{path.parent}` (writes {rundir.LATEST_POLICY}, keeps the parameters bit for "
        f"bit), then evaluate with --checkpoint latest"
    )


def resolve_checkpoint(run_dir: Path, checkpoint: str) -> tuple[Path, str]:
    """The file to read for ``--checkpoint`` and a label of what it is.

    Raises:
      FileNotFoundError: nothing to read there (the message lists what was tried).
    """
    best, latest = rundir.BEST_POLICY, rundir.LATEST_POLICY
    run_dir = Path(run_dir)
    if checkpoint == "best":
        if (run_dir / best).exists():
            return run_dir / best, "best"
        checkpoint, note = "latest", "latest (no finished evaluation lap, so no best)"
    else:
        note = checkpoint
    folder = run_dir if checkpoint == "latest" else Path(checkpoint)
    if folder.suffix == ".msgpack" and folder.is_file():
        return folder, note
    for name in (latest, rundir.CHECKPOINT, rundir.LEGACY[0]):
        if (folder / name).exists():
            return folder / name, note
    raise FileNotFoundError(
        f"no policy in {folder}: --checkpoint takes 'best', 'latest', a .msgpack "
        f"policy or a folder holding {latest} or {rundir.CHECKPOINT}"
    )


def restore(run_dir: Path, checkpoint: str = "best"):
    """(evaluator, params, obs_stats, metadata, label) of a run's policy.

    The `PolicyEvaluator` of the run's config (one env, on one device: a run trained
    on several devices is evaluated anywhere); templates come from
    ``jax.eval_shape`` (shapes and dtypes only), so no env batch is built.
    """
    run_dir = Path(run_dir)
    config = load_config(run_dir)
    evaluator = PolicyEvaluator.for_config(config)
    path, label = resolve_checkpoint(run_dir, checkpoint)
    if path.name in (rundir.CHECKPOINT, rundir.LEGACY[0]):
        params, stats, meta = _from_state_checkpoint(evaluator, path)
    else:
        params, stats, meta = ckpt.load_policy(
            path, *evaluator.templates(), evaluator.config
        )
    return evaluator, params, stats, meta, label


def evaluate(
    run_dir: str | Path,
    checkpoint: str = "best",
    laps: int = 1,
    out: str | Path | None = None,
) -> dict:
    """Drive ``laps`` deterministic laps, write telemetry and summary; return it."""
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / rundir.EVALUATION
    evaluator, params, obs_stats, meta, label = restore(run_dir, checkpoint)
    if not isinstance(meta, dict):
        meta = {}
    out.mkdir(parents=True, exist_ok=True)
    # Lap 0 and the figures over the offset and sampled laps: the program of the
    # trainer's evaluations, so a re-driven policy reads what training read.
    robust = evaluator.evaluate_policy(
        params, obs_stats, env_steps=max(int(meta.get("env_steps", 0)), 0)
    )
    first, evaluation = lap_results.split_evaluation(robust["summary"])
    rows = [
        lap_results.write_lap(
            out,
            0,
            {"telemetry": robust["telemetry"], "summary": first},
            evaluator.config.car,
        )
    ]
    for i in range(1, laps):
        lap = evaluator.evaluate(params, obs_stats, seed=i)
        rows.append(lap_results.write_lap(out, i, lap, evaluator.config.car))
    summary = {
        "run_dir": str(run_dir),
        "checkpoint": label,
        "car": evaluator.config.car,
        "track": evaluator.config.track,
        "env_steps": int(meta.get("env_steps", -1)),
        "iteration": int(meta.get("iteration", -1)),
        "laps": rows,
        "evaluation": evaluation,
    }
    lap_results.write_summary(out, summary)
    return summary


CONTROLLERS = ("classical",)


def evaluate_controller(
    car: str | cars.Car,
    controller: str = "classical",
    track: str = "brondehach",
    laps: int = 1,
    out: str | Path | None = None,
) -> dict:
    """Drive ``laps`` episodes of a controller of :mod:`a4wd_jax.baselines`, write
    the telemetry and the summary as :func:`evaluate` does; return the summary."""
    if controller not in CONTROLLERS:
        raise ValueError(
            f"controller must be one of {list(CONTROLLERS)}, got {controller!r}"
        )
    vehicle = cars.build(car)  # built once, passed down (ValueError naming kinds)
    car = vehicle.name
    out = Path(out) if out is not None else Path(f"{controller}_{car}")
    env = make_env(car=vehicle, track=track)
    plan = baselines.make_plan(vehicle, env.track)
    run = jax.jit(lambda key: baselines.drive_classical(env, plan, key))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(laps):
        lap = lap_results.episode_result(
            env, *jax.device_get(run(jax.random.PRNGKey(i)))
        )
        rows.append(lap_results.write_lap(out, i, lap, car))
    summary = {"controller": controller, "car": car, "track": track, "laps": rows}
    lap_results.write_summary(out, summary)
    return summary


def _print_laps(summary: dict) -> None:
    for row in summary["laps"]:
        lap = f"{row['lap_time']:.2f} s" if row["finished"] else "not finished"
        print(
            f"lap {row['lap']}: {lap}, {row['distance']:.0f} m, {row['reason']}, "
            f"top {row['top_speed'] * 3.6:.0f} km/h, "
            f"peak {row['peak_combined_g']:.2f} g"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m a4wd_jax.evaluate",
        description="Drive deterministic laps with a run's checkpoint and save the "
        "telemetry (.npz) and a summary (JSON).",
    )
    p.add_argument(
        "run_dir", nargs="?", help="training run directory (config.json, checkpoint)"
    )
    p.add_argument(
        "--checkpoint",
        default="best",
        help="'best' (the fastest evaluation lap's policy, default), 'latest', a "
        ".msgpack policy or a folder holding one",
    )
    p.add_argument("--laps", type=int, default=1, help="number of laps (default 1)")
    p.add_argument(
        "--out", help="output folder (default RUN_DIR/evaluation, or CONTROLLER_CAR)"
    )
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        help="drive this controller of a4wd_jax.baselines instead of a policy",
    )
    p.add_argument("--car", help="with --controller: active, passive or fixed_split")
    p.add_argument("--track", default="brondehach", help="with --controller")
    args = p.parse_args(argv)
    if args.laps < 1:
        p.error("--laps must be >= 1")
    if args.controller is None and args.run_dir is None:
        p.error("give a run directory, or --controller with --car")
    if args.controller is not None and (args.run_dir is not None or args.car is None):
        p.error("--controller takes --car and no run directory")
    xla_cache.enable()
    try:
        if args.controller is not None:
            summary = evaluate_controller(
                args.car, args.controller, args.track, args.laps, args.out
            )
            print(f"{args.controller} controller, {args.car} car, {args.track}")
        else:
            summary = evaluate(args.run_dir, args.checkpoint, args.laps, args.out)
            print(f"{summary['checkpoint']} policy, {summary['env_steps']} env steps")
    except (OSError, ValueError, TypeError, KeyError) as e:  # CheckpointError too
        print(f"error: {e}", file=sys.stderr)
        return 2
    _print_laps(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
