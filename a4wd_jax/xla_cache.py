"""The persistent XLA compilation cache of the command lines (its one owner).

`python -m a4wd_jax.train`, `evaluate`, `report` and `experiments/study.py` call
:func:`enable` first, so a program compiled once (a trainer's iteration, an
evaluation lap) is read from disk by every later process that builds the same
computation: on this repository's 2-core machine a second `evaluate` of a run takes
18 s instead of 34 s, and a training chunk resumed by `study.py` skips most of its
compile. JAX keys each entry by the computation, the compile options, the devices and
the jax/jaxlib versions, so a cached executable is the one XLA would compile; a change
to the code that changes the computation is a new entry, never a stale one.

The folder, first match wins:

1. ``$A4WD_JAX_CACHE``: a folder, or ``off`` (also ``0``, ``no``, ``false``, empty)
   to compile everything afresh (the benchmark's end-to-end rows do);
2. ``$JAX_COMPILATION_CACHE_DIR``: JAX's own variable (the tests' session cache);
3. ``$XDG_CACHE_HOME/a4wd_jax/xla``, else ``~/.cache/a4wd_jax/xla``.

Only programs that take at least JAX's ``jax_persistent_cache_min_compile_time_secs``
(1 s by default) to compile are written; a few MB per configuration.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

ENV = "A4WD_JAX_CACHE"
OFF = ("off", "0", "no", "false", "")


def cache_dir(environ: Mapping[str, str] | None = None) -> Path | None:
    """The cache folder the variables of ``environ`` (default ``os.environ``) select,
    or None when the cache is off."""
    environ = os.environ if environ is None else environ
    if ENV in environ:
        value = environ[ENV].strip()
        return None if value.lower() in OFF else Path(value).expanduser()
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(environ["JAX_COMPILATION_CACHE_DIR"])
    base = environ.get("XDG_CACHE_HOME") or str(Path("~/.cache").expanduser())
    return Path(base) / "a4wd_jax" / "xla"


def enable(environ: Mapping[str, str] | None = None) -> Path | None:
    """Point JAX's persistent compilation cache at :func:`cache_dir`'s folder
    (created if missing); returns it, or None when off. Call before the first
    compilation. A folder that cannot be created leaves the cache off, with a
    warning, rather than stopping the run."""
    import jax

    path = cache_dir(environ)
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        import warnings

        warnings.warn(f"compilation cache off: cannot create {path}: {e}", stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path
