"""Convert the first CPU runs' whole-state checkpoints to policy exports.

``python experiments/convert_checkpoints.py experiments/results/cpu_active_s0 ...``

Those runs (issue "the active car must learn torque vectoring", before it) were
trained with unclipped Gaussian samples sent to the env and without observation
statistics; their ``checkpoint.npz`` stores the training state's leaves by position,
parameters first. This script

* records what they were trained with in ``config.json``
  (``policy_dist = "unclipped_gaussian"``, ``normalize_obs = false``: evaluation laps
  drive the Gaussian's mean as those runs' own evaluation laps did);
* writes their parameters, with identity observation statistics (unused when
  ``normalize_obs`` is off), as ``policy.msgpack`` (:mod:`a4wd_jax.checkpoint`), which
  ``python -m a4wd_jax.evaluate RUN --checkpoint latest`` reads;
* removes ``checkpoint.npz`` / ``checkpoint.json``: the training state of the old code
  cannot be resumed by the new one.

``--upgrade RUN ...`` brings exports written by that first conversion (before policy
exports recorded ``normalize_obs`` and the car, and before the observation count was
an integer) to the current format: the two fields from the run's ``config.json``, the
count as int32 (it is 1e-4, the prior, in those identity statistics, so it becomes 0;
unused with ``normalize_obs`` off). The parameters are copied bit for bit.

``--value-mean-scaled RUN ...`` converts a ``metrics.csv`` whose ``value_mean`` column
was written in the learner's scaled units (before ``ppo`` logged it in the env's
units): the column is divided by the run's ``reward_scale``. Only
``experiments/results/cpu_active_s0`` needed it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np

from a4wd_jax import checkpoint as ckpt
from a4wd_jax import normalization as obs_norm
from a4wd_jax import rundir
from a4wd_jax.config import TrainConfig
from a4wd_jax.files import write_atomic
from a4wd_jax.rundir import LATEST_POLICY
from a4wd_jax.train import Trainer

LEGACY_NPZ, LEGACY_JSON = rundir.LEGACY  # the first trainer's checkpoint


def convert(run_dir: Path) -> Path:
    cfg_path = run_dir / rundir.CONFIG
    data = json.loads(cfg_path.read_text())
    data.setdefault("policy_dist", "unclipped_gaussian")
    data.setdefault("normalize_obs", False)
    config = TrainConfig.from_json(json.dumps(data))
    meta = json.loads((run_dir / LEGACY_JSON).read_text())
    trainer = Trainer(config)
    params_t, _ = trainer.templates()
    leaves, treedef = jax.tree_util.tree_flatten(params_t)
    with np.load(run_dir / LEGACY_NPZ) as z:
        stored = [z[f"leaf_{i:05d}"] for i in range(len(leaves))]
    for value, ref in zip(stored, leaves, strict=True):
        if value.shape != ref.shape or value.dtype != ref.dtype:
            raise SystemExit(f"{run_dir}: parameter {value.shape} != {ref.shape}")
    params = jax.tree_util.tree_unflatten(treedef, stored)
    record = {
        "env_steps": meta["env_steps"],
        "iteration": meta["iteration"],
        "converted_from": "checkpoint.npz (leaves by position)",
    }
    path = ckpt.export_policy(
        run_dir / LATEST_POLICY,
        params,
        obs_norm.init(trainer.env.observation_size),
        config,
        record,
    )
    cfg_path.write_text(config.to_json())
    (run_dir / LEGACY_NPZ).unlink()
    (run_dir / LEGACY_JSON).unlink()
    return path


def upgrade(run_dir: Path) -> Path:
    """Rewrite ``run_dir/policy.msgpack`` in the current policy format."""
    from flax import serialization

    config = TrainConfig.from_json((run_dir / rundir.CONFIG).read_text())
    path = run_dir / LATEST_POLICY
    record = serialization.msgpack_restore(path.read_bytes())
    if record.get("format") != ckpt.POLICY_FORMAT:
        raise SystemExit(f"{path}: format {record.get('format')}, expected 1")
    record.setdefault("normalize_obs", bool(config.normalize_obs))
    record.setdefault("car", config.car)
    stats = record["obs_stats"]
    stats["count"] = np.asarray(stats["count"]).astype(np.int32)
    write_atomic(path, serialization.msgpack_serialize(record))
    return path


def rescale_value_mean(run_dir: Path) -> Path:
    """``value_mean`` of ``run_dir/metrics.csv`` from scaled to the env's units."""
    import csv

    config = TrainConfig.from_json((run_dir / rundir.CONFIG).read_text())
    path = run_dir / rundir.METRICS
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        fields, rows = reader.fieldnames, list(reader)
    for row in rows:
        row["value_mean"] = repr(float(row["value_mean"]) / config.reward_scale)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)
    return path


if __name__ == "__main__":
    args = sys.argv[1:]
    step = convert
    if args and args[0] in ("--upgrade", "--value-mean-scaled"):
        step = upgrade if args[0] == "--upgrade" else rescale_value_mean
        args = args[1:]
    for arg in args:
        print(step(Path(arg)))
