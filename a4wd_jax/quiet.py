"""Silence exactly one start-up message: brax's optional MuJoCo-warp import.

brax imports ``mujoco.mjx.warp``, which prints ``Failed to import warp: No module
named 'warp'`` and ``Failed to import mujoco_warp: ...`` whenever NVIDIA's optional
``warp`` package is missing (always, on a CPU machine), before any command of ours
says anything. :func:`install` (called by ``a4wd_jax/__init__.py``) puts an import
hook in front of Python's finders that runs that one module's import with its
standard output captured, and prints every captured line but those two. Nothing else
is touched: no other module, no warning filter, no logging level.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.util
import io
import sys

MODULE = "mujoco.mjx.warp"
MESSAGES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def filter_lines(text: str) -> str:
    """``text`` without the lines that start with one of :data:`MESSAGES`."""
    keep = [x for x in text.splitlines(True) if not x.startswith(MESSAGES)]
    return "".join(keep)


class _QuietLoader(importlib.abc.Loader):
    def __init__(self, loader):
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        out = io.StringIO()
        try:
            with contextlib.redirect_stdout(out):
                self._loader.exec_module(module)
        finally:
            sys.stdout.write(filter_lines(out.getvalue()))


class _QuietFinder(importlib.abc.MetaPathFinder):
    def __init__(self):
        self._busy = False

    def find_spec(self, name, path=None, target=None):
        if name != MODULE or self._busy:
            return None
        self._busy = True  # find the real spec with the other finders
        try:
            spec = importlib.util.find_spec(name)
        finally:
            self._busy = False
        if spec is None or spec.loader is None:
            return None
        spec.loader = _QuietLoader(spec.loader)
        return spec


def install() -> None:
    """Put the hook in front of the finders (once)."""
    if not any(isinstance(f, _QuietFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietFinder())
