"""Shared test helpers: the reference data of ../shared/data, and a compile cache.

JAX's persistent compilation cache is pointed at one temporary folder for the whole
session (``JAX_COMPILATION_CACHE_DIR``, inherited by the subprocesses that the CLI and
crash tests start), so a program that several tests or processes build (a trainer of
the tiny preset, say) is compiled once. It changes no result: a cached executable is
the program XLA compiled for the same computation.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="a4wd_jax_cc_")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")


def pytest_configure(config):
    import jax

    jax.config.update(
        "jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"]
    )
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


def shared_file(*parts: str) -> Path:
    """A file of ../shared/data; the test is skipped (with the path) if it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"reference data not found: {path}")
    return path


@pytest.fixture(scope="module")
def oval(tmp_path_factory) -> str:
    """A short simple track: a 100 m x 30 m-radius oval, 12 m wide (388 m), as a
    track table file (the path)."""
    from a4wd_jax import track as trk

    path = tmp_path_factory.mktemp("tracks") / "oval"
    trk.save_table(trk.stadium(100.0, 30.0, 12.0), path, {"source": "test oval"})
    return str(path.with_suffix(".npz"))
