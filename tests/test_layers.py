"""STYLE.md's layers: physics and geometry import no learning or environment code."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "a4wd_jax"
LOW_LAYERS = [
    "pytree",
    "tire",
    "powertrain",
    "dynamics",
    "cars",
    "track",
    "lidar",
    "raceline",
]
FORBIDDEN = {"flax", "optax", "brax", "gymnasium", "matplotlib"}
HIGHER = {
    "env",
    "wrappers",
    "gym",
    "networks",
    "distributions",
    "normalization",
    "checkpoint",
    "rundir",
    "ppo",
    "train",
    "evaluate",
    "analysis",
    "plots",
    "baselines",
    "references",
}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            if node.module == "a4wd_jax":
                names.update(f"a4wd_jax.{alias.name}" for alias in node.names)
    return names


@pytest.mark.parametrize("module", LOW_LAYERS)
def test_low_layers_import_nothing_above_them(module):
    path = PACKAGE / f"{module}.py"
    if not path.exists():
        pytest.skip(f"{path.name} not written yet")
    for name in _imports(path):
        top = name.split(".")[0]
        assert top not in FORBIDDEN, f"{module} imports {name}"
        parts = name.split(".")
        if top == "a4wd_jax" and len(parts) > 1:
            assert parts[1] not in HIGHER, f"{module} imports {name}"


def test_analysis_is_a_numpy_only_telemetry_library():
    # The trainer (learning layer) uses it for its evaluation laps: that is only
    # downward if analysis itself stands on numpy alone.
    tops = {name.split(".")[0] for name in _imports(PACKAGE / "analysis.py")}
    assert tops <= {"__future__", "dataclasses", "numpy"}, tops


def test_importing_physics_loads_no_learning_library():
    code = (
        "import sys, a4wd_jax.cars, a4wd_jax.dynamics;"
        f"print(sorted(m for m in {sorted(FORBIDDEN)!r} if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]"
