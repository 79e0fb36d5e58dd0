"""Checkpoints of a run: the whole training state, and policy exports.

Two kinds of file, each written atomically (a temporary file, flushed and fsynced,
then renamed over the old one), so a crash leaves the previous complete file:

* ``checkpoint.npz`` + ``checkpoint.json``: the whole :class:`a4wd_jax.ppo.TrainState`
  (parameters, optimizer, env states, observation statistics, RNG, counters), for
  ``--resume``. Leaves are stored in the order of the state's pytree.
* a **policy export** (``best_policy.msgpack``, ``policy.msgpack``): what a
  deterministic lap needs and nothing else, keyed by name, in one file: the network
  parameters, the observation statistics (``normalize_obs``), the policy's distribution
  kind and a JSON metadata record (env steps, iteration, lap time). Serialised with
  flax's msgpack (no pickle). A file whose names or shapes do not match the
  configuration's network is refused with the first mismatching key.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np
from flax import serialization

POLICY_FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint or policy file is missing, corrupt or does not fit the config."""


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _gather(tree):
    """The tree's leaves as host numpy arrays (all processes take part)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        leaves = [multihost_utils.process_allgather(x, tiled=True) for x in leaves]
    return [np.asarray(jax.device_get(x)) for x in leaves]


# The whole training state.


def save_checkpoint(run_dir: Path, ts, extra: dict) -> Path:
    """Write the whole training state ``ts`` (and ``extra`` as JSON) atomically."""
    arrays = {f"leaf_{i:05d}": x for i, x in enumerate(_gather(ts))}
    path = run_dir / "checkpoint.npz"
    if jax.process_index() != 0:
        return path
    tmp = run_dir / "checkpoint.tmp.npz"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    meta = {"num_leaves": len(arrays), **extra}
    tmp_meta = run_dir / "checkpoint.tmp.json"
    tmp_meta.write_text(json.dumps(meta, indent=2))
    os.replace(tmp, path)
    os.replace(tmp_meta, run_dir / "checkpoint.json")
    return path


def load_checkpoint(run_dir: Path, template) -> tuple:
    """Restore a state with the template's structure, shapes, dtypes and shardings.

    Returns:
      (state, the metadata of ``checkpoint.json``).
    """
    path = run_dir / "checkpoint.npz"
    if not path.exists():
        raise CheckpointError(f"no checkpoint in {run_dir} (expected {path.name})")
    leaves, treedef = jax.tree_util.tree_flatten(template)
    try:
        with np.load(path) as data:
            stored = [data[f"leaf_{i:05d}"] for i in range(len(data.files))]
        meta = json.loads((run_dir / "checkpoint.json").read_text())
    except (OSError, ValueError, KeyError) as e:
        raise CheckpointError(f"{path}: unreadable checkpoint ({e})") from None
    if len(stored) != len(leaves):
        raise CheckpointError(
            f"{path}: {len(stored)} arrays, the configuration needs {len(leaves)}"
        )
    restored = []
    for i, (value, ref) in enumerate(zip(stored, leaves, strict=True)):
        if value.shape != ref.shape or value.dtype != ref.dtype:
            raise CheckpointError(
                f"{path}: array {i} is {value.dtype}{list(value.shape)}, "
                f"expected {ref.dtype}{list(ref.shape)}"
            )
        restored.append(jax.device_put(value, ref.sharding))
    return jax.tree_util.tree_unflatten(treedef, restored), meta


# Policy exports.


def export_policy(path: Path, params, obs_stats, config, meta: dict) -> Path:
    """Write a policy export (see the module docstring) atomically; returns ``path``.

    Args:
      params: the network's variables (``{"params": {...}}``).
      obs_stats: :class:`a4wd_jax.normalization.RunningStats`.
      config: the run's config (its ``policy_dist``, ``normalize_obs`` and ``car``
        are stored with the parameters).
      meta: JSON-serialisable record (NaN becomes null).
    """
    from a4wd_jax.analysis import json_safe

    params_np, stats_np = jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure((params, obs_stats)),
        _gather((params, obs_stats)),
    )
    record = {
        "format": POLICY_FORMAT,
        "policy_dist": config.policy_dist,
        "normalize_obs": bool(config.normalize_obs),
        "car": config.car,
        "meta": json.dumps(json_safe(meta), allow_nan=False),
        "params": serialization.to_state_dict(params_np),
        "obs_stats": {
            "mean": stats_np.mean,
            "var": stats_np.var,
            "count": stats_np.count,
        },
    }
    if jax.process_index() == 0:
        _write_atomic(Path(path), serialization.msgpack_serialize(record))
    return Path(path)


def _key(path) -> str:
    return "/".join(str(getattr(k, "key", k)) for k in path)


def _match(stored, template, where: str):
    """``stored`` (nested dicts of arrays) restored onto ``template``'s structure."""
    want = {_key(p): x for p, x in jax.tree_util.tree_flatten_with_path(template)[0]}
    have = {_key(p): x for p, x in jax.tree_util.tree_flatten_with_path(stored)[0]}
    for name in sorted(set(want) | set(have)):
        if name not in have:
            raise CheckpointError(f"{where}: missing {name!r}")
        if name not in want:
            raise CheckpointError(f"{where}: unexpected {name!r}")
        a, b = np.asarray(have[name]), want[name]
        if a.dtype != b.dtype:
            raise CheckpointError(f"{where}: {name!r} is {a.dtype}, expected {b.dtype}")
        if a.shape != tuple(b.shape):
            raise CheckpointError(
                f"{where}: {name!r} has shape {list(a.shape)}, expected {list(b.shape)}"
            )
    leaves = [
        np.asarray(have[_key(p)])
        for p, x in jax.tree_util.tree_flatten_with_path(template)[0]
    ]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)


def _read_policy(path: Path) -> dict:
    """The raw record of a policy export (CheckpointError if it is not one)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"no policy file {path}")
    try:
        record = serialization.msgpack_restore(path.read_bytes())
        record["meta"] = json.loads(record["meta"])
        for key in ("format", "policy_dist", "normalize_obs", "params", "obs_stats"):
            record[key]
    except Exception as e:  # msgpack raises several unrelated types on bad bytes
        raise CheckpointError(f"{path}: not a policy export ({e})") from None
    return record


def policy_meta(path: Path) -> dict:
    """The JSON record stored in a policy export."""
    return _read_policy(path)["meta"]


def load_policy(path: Path, params_template, stats_template, config):
    """Read a policy export onto the templates' structure, for ``config``'s run.

    Returns:
      (params, obs_stats, meta dict).

    Raises:
      CheckpointError: missing, corrupt, another format, distribution, observation
        normalisation or car than ``config``'s, or a key or shape that does not match
        the templates (the first such key is named).
    """
    record = _read_policy(path)
    fmt, meta, kind = record["format"], record["meta"], record["policy_dist"]
    stored_params, stored_stats = record["params"], record["obs_stats"]
    if fmt != POLICY_FORMAT:
        raise CheckpointError(f"{path}: format {fmt}, this code reads {POLICY_FORMAT}")
    for field, stored in (
        ("policy_dist", kind),
        ("normalize_obs", record["normalize_obs"]),
        ("car", record.get("car", config.car)),
    ):
        if stored != getattr(config, field):
            raise CheckpointError(
                f"{path}: a policy with {field}={stored!r}, the configuration says "
                f"{getattr(config, field)!r}"
            )
    params = _match(stored_params, params_template, str(path))
    stats_dict = {
        "mean": stats_template.mean,
        "var": stats_template.var,
        "count": stats_template.count,
    }
    stats = _match(stored_stats, stats_dict, str(path))
    return params, stats_template.replace(**stats), meta
