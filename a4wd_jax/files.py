"""How the package writes files: atomically, and JSON strictly (no NaN).

The files that a crash must not tear (checkpoints, policy exports, ``config.json``,
``run.json``, an evaluation's ``summary.json``) go through `write_atomic` (a
temporary file beside the target, flushed and fsynced, then renamed over it, the
rename made durable too), so a crash at any moment leaves either the previous
complete file or the new one. Logs that only grow (``metrics.csv``,
``evals/summary.jsonl``) are appended to and trimmed back to the checkpoint on
resume (`a4wd_jax.rundir`). `json_safe` turns numpy values and non-finite floats
into what strict JSON holds (NaN and inf become null).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the old file or the new one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    try:  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:  # pragma: no cover - directories cannot be fsynced everywhere
        pass


def json_safe(obj):
    """``obj`` with NaN/inf floats as None and numpy scalars/arrays as Python values."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def json_text(data, indent: int | None = 2) -> str:
    """``data`` as strict JSON text (`json_safe` first), ending in a newline."""
    return json.dumps(json_safe(data), indent=indent, allow_nan=False) + "\n"


def write_json(path: Path, data, indent: int | None = 2) -> None:
    """Write ``data`` as strict JSON (`json_text`), atomically (`write_atomic`)."""
    write_atomic(path, json_text(data, indent).encode())
