"""Quiet start-up: brax's optional MuJoCo-warp messages, and nothing else, silenced."""

from __future__ import annotations

import subprocess
import sys

from a4wd_jax import quiet


def test_only_the_two_warp_lines_are_filtered():
    text = (
        "Failed to import warp: No module named 'warp'\n"
        "something else\n"
        "Failed to import mujoco_warp: No module named 'warp'\n"
        "  Failed to import warp: (indented: not the message)\n"
    )
    assert quiet.filter_lines(text) == (
        "something else\n  Failed to import warp: (indented: not the message)\n"
    )


def test_importing_the_env_prints_nothing():
    """In a fresh interpreter (the hook must be in place before brax's import)."""
    out = subprocess.run(
        [sys.executable, "-c", "import a4wd_jax.env, a4wd_jax.wrappers"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "warp" not in out.stdout + out.stderr
    assert out.stdout == ""
