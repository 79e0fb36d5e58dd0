"""Checkpoints of a run: the whole training state, and policy exports.

Two kinds of file, each one self-contained unit written atomically (`a4wd_jax.files`),
flax msgpack (no pickle) with a format number: ``checkpoint.msgpack``, the whole
:class:`a4wd_jax.ppo.TrainState` and its metadata for ``--resume``, leaves keyed by
their path in the state's pytree (`save_checkpoint`, `load_checkpoint`; the outputs of
:data:`DERIVED` are not stored); and a **policy export** (``best_policy.msgpack``,
``policy.msgpack``: what a deterministic lap needs and nothing else, keyed by name:
the network parameters, the observation statistics, the distribution kind and a JSON
metadata record; `export_policy`, `load_policy`). A file that does not fit the
configuration is refused with the first mismatching key (`CheckpointError`); the
first trainer's runs are read by :func:`load_legacy_checkpoint`. Which file of a run
directory holds what is `a4wd_jax.rundir`'s.

Details: docs/run_directory.md, "Checkpoint" and "policy export".
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from a4wd_jax.files import json_safe, write_atomic

POLICY_FORMAT = 1
STATE_FORMAT = 2  # format 1: the positional checkpoint.npz of the first trainer
# Per-step outputs of the env state, recomputed by every step (not stored).
DERIVED = ("env_state/info/telemetry/", "env_state/info/final_obs")


class CheckpointError(ValueError):
    """A checkpoint or policy file is missing, corrupt or does not fit the config."""


def _gather(tree):
    """The tree's leaves as host numpy arrays (all processes take part)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        leaves = [multihost_utils.process_allgather(x, tiled=True) for x in leaves]
    return [np.asarray(jax.device_get(x)) for x in leaves]


def _name(entry) -> str:
    for attr in ("name", "key", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def key_of(path) -> str:
    """A pytree path as a name: ``params/params/Dense_0/kernel``."""
    return "/".join(_name(k) for k in path)


def named_leaves(tree) -> dict:
    """{name: leaf} of a pytree (names from :func:`key_of`)."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {key_of(p): x for p, x in flat}


def is_derived(name: str) -> bool:
    return any(name == d or name.startswith(d) for d in DERIVED)


def _check_match(have: dict, want: dict, where: str) -> None:
    """CheckpointError naming the first key that differs in name or array.

    Keys are checked in the template's order (``want``: a training state's
    parameters first), then any unexpected stored key (sorted).
    """
    for name in [*want, *sorted(set(have) - set(want))]:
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


def _put(value: np.ndarray, ref):
    """``value`` as a global array with the template's sharding (if it has one)."""
    sharding = getattr(ref, "sharding", None)
    if sharding is None:
        return jax.numpy.asarray(value)
    return jax.make_array_from_callback(value.shape, sharding, lambda i: value[i])


# The whole training state.


def save_checkpoint(path: Path, ts, meta: dict) -> Path:
    """Write the whole training state ``ts`` and ``meta`` (JSON) as one atomic file.

    Returns:
      ``path``. Only process 0 writes (every process gathers its shards).
    """
    names = list(named_leaves(ts))
    arrays = dict(zip(names, _gather(ts), strict=True))
    path = Path(path)
    if jax.process_index() != 0:
        return path
    record = {
        "format": STATE_FORMAT,
        "meta": json.dumps(json_safe(meta), allow_nan=False),
        "state": {k: v for k, v in arrays.items() if not is_derived(k)},
    }
    write_atomic(path, serialization.msgpack_serialize(record))
    return path


def read_checkpoint(path: Path) -> tuple[dict, dict]:
    """(arrays by name, metadata) of a checkpoint file; CheckpointError if not one."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"no checkpoint {path}")
    try:
        record = serialization.msgpack_restore(path.read_bytes())
        fmt, state = record["format"], record["state"]
        meta = json.loads(record["meta"])
    except Exception as e:  # msgpack raises several unrelated types on bad bytes
        kind = type(e).__name__
        raise CheckpointError(f"{path}: not a checkpoint ({kind}: {e})") from None
    if fmt != STATE_FORMAT:
        raise CheckpointError(f"{path}: format {fmt}, this code reads {STATE_FORMAT}")
    if not isinstance(meta, dict) or not all(
        isinstance(meta.get(k), int) for k in ("iteration", "env_steps")
    ):
        raise CheckpointError(f"{path}: its record has no iteration and env_steps")
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a checkpoint (no state arrays)")
    return state, meta


def load_checkpoint(path: Path, template) -> tuple:
    """Restore a state with the template's structure, shapes, dtypes and shardings.

    ``template`` may hold arrays or ``jax.ShapeDtypeStruct`` (from ``eval_shape``;
    give them a ``sharding`` to place the restored arrays). A run of the first trainer
    (``checkpoint.npz``) is read by :func:`load_legacy_checkpoint`.

    Returns:
      (state, metadata).

    Raises:
      CheckpointError: no checkpoint, a corrupt one, another format, or a key, shape
        or dtype that does not match the template (the first such key is named).
    """
    path = Path(path)
    stored, meta = read_checkpoint(path)
    want = {k: v for k, v in named_leaves(template).items() if not is_derived(k)}
    _check_match(stored, want, str(path))
    leaves = []
    for name, ref in named_leaves(template).items():
        if is_derived(name):
            value = np.zeros(ref.shape, ref.dtype)
        else:
            value = np.asarray(stored[name])
        leaves.append(_put(value, ref))
    treedef = jax.tree_util.tree_structure(template)
    return jax.tree_util.tree_unflatten(treedef, leaves), meta


def policy_from_state(path: Path, params_template, stats_template) -> tuple:
    """(params, obs_stats, metadata) out of a whole-state checkpoint, by name: the
    ``params/...`` and ``obs_stats/...`` leaves, onto the templates (no optimizer or
    env state needed to read them).

    Raises:
      CheckpointError: as :func:`read_checkpoint`, or a key or array that does not
        match the templates (the first such key is named).
    """
    stored, meta = read_checkpoint(path)
    out = []
    for field, template in (("params", params_template), ("obs_stats", stats_template)):
        want = {f"{field}/{k}": v for k, v in named_leaves(template).items()}
        have = {k: v for k, v in stored.items() if k.startswith(f"{field}/")}
        _check_match(have, want, str(path))
        leaves = [np.asarray(have[k]) for k in want]
        treedef = jax.tree_util.tree_structure(template)
        out.append(jax.tree_util.tree_unflatten(treedef, leaves))
    return out[0], out[1], meta


def read_legacy_meta(path: Path) -> dict:
    """The metadata (``checkpoint.json``) of a first-trainer checkpoint."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{path}: {e}") from None


def load_legacy_checkpoint(arrays: Path, meta: Path, template) -> tuple:
    """Read the first trainer's checkpoint (``arrays``: leaves by position in an
    ``.npz``; ``meta``: its JSON record) into the template's structure."""
    path = Path(arrays)
    leaves, treedef = jax.tree_util.tree_flatten(template)
    try:
        with np.load(path) as data:
            stored = [data[f"leaf_{i:05d}"] for i in range(len(data.files))]
        record = json.loads(Path(meta).read_text())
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
        restored.append(_put(value, ref))
    return jax.tree_util.tree_unflatten(treedef, restored), record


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
        write_atomic(Path(path), serialization.msgpack_serialize(record))
    return Path(path)


def _match(stored, template, where: str):
    """``stored`` (nested dicts of arrays) restored onto ``template``'s structure."""
    want, have = named_leaves(template), named_leaves(stored)
    _check_match(have, want, where)
    leaves = [np.asarray(have[name]) for name in want]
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
        if not isinstance(record["meta"], dict):
            raise TypeError("its record is not a JSON object")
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
