"""Where the command lines' persistent compilation cache lives (a4wd_jax.xla_cache)."""

from pathlib import Path

import jax
import pytest

from a4wd_jax import xla_cache


def test_cache_dir_resolution_order(tmp_path):
    home = str(tmp_path / "xdg")
    assert xla_cache.cache_dir({"XDG_CACHE_HOME": home}) == Path(
        home, "a4wd_jax", "xla"
    )
    jax_own = {"XDG_CACHE_HOME": home, "JAX_COMPILATION_CACHE_DIR": "/j"}
    assert xla_cache.cache_dir(jax_own) == Path("/j")
    ours = {**jax_own, "A4WD_JAX_CACHE": str(tmp_path / "ours")}
    assert xla_cache.cache_dir(ours) == tmp_path / "ours"
    for off in ("off", "OFF", "0", "no", "false", "", "  "):
        assert xla_cache.cache_dir({**ours, "A4WD_JAX_CACHE": off}) is None
    assert xla_cache.cache_dir({}) == Path("~/.cache/a4wd_jax/xla").expanduser()


@pytest.fixture
def restore_cache_dir():
    before = jax.config.jax_compilation_cache_dir
    yield
    jax.config.update("jax_compilation_cache_dir", before)


def test_enable_points_jax_at_the_folder_or_leaves_it(tmp_path, restore_cache_dir):
    before = jax.config.jax_compilation_cache_dir
    assert xla_cache.enable({"A4WD_JAX_CACHE": "off"}) is None
    assert jax.config.jax_compilation_cache_dir == before
    target = tmp_path / "a" / "b"
    assert xla_cache.enable({"A4WD_JAX_CACHE": str(target)}) == target
    assert target.is_dir() and jax.config.jax_compilation_cache_dir == str(target)
    blocked = tmp_path / "file"
    blocked.write_text("")
    with pytest.warns(UserWarning, match="compilation cache off"):
        assert xla_cache.enable({"A4WD_JAX_CACHE": str(blocked / "x")}) is None
