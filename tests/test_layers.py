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
    "car_torcs",
    "track",
    "track_torcs",
    "track_tumftm",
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
    "policy_eval",
    "train",
    "evaluate",
    "analysis",
    "lap_results",
    "report",
    "plots",
    "baselines",
    "envelopes",
    "qss",
}


def _imports(path: Path, top_only: bool = False) -> set[str]:
    """The modules ``path`` imports: anywhere, or (``top_only``) at its top level."""
    tree = ast.parse(path.read_text())
    names = set()
    for node in tree.body if top_only else ast.walk(tree):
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


def _module_level_imports(path: Path) -> set[str]:
    """The package modules that ``path`` imports at its top level (not in functions)."""
    names = _imports(path, top_only=True)
    return {n.split(".")[1] for n in names if n.startswith("a4wd_jax.")}


def test_no_import_cycle_between_package_modules():
    graph = {
        p.stem: _module_level_imports(p) & {q.stem for q in PACKAGE.glob("*.py")}
        for p in PACKAGE.glob("*.py")
        if p.stem != "__init__"
    }
    state = {}  # 1: on the current path, 2: done

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            assert state.get(nxt) != 1, " -> ".join([*path, node, nxt])
            if nxt not in state:
                visit(nxt, [*path, node])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    assert {"train", "track", "rundir"} <= graph.keys()  # the walk saw the package


def test_package_imports_are_at_module_top_or_say_why_not():
    """A function-local import of a package module hides the import graph; each one
    left must carry a comment (on its line or the three above) that says why."""
    hidden = []
    for path in sorted(PACKAGE.glob("*.py")):
        lines = path.read_text().splitlines()
        tree = ast.parse("\n".join(lines))
        top = {id(node) for node in tree.body}
        for node in ast.walk(tree):
            if not isinstance(node, ast.Import | ast.ImportFrom) or id(node) in top:
                continue
            mods = (
                [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else [a.name for a in node.names]
            )
            if not any(m.split(".")[0] == "a4wd_jax" for m in mods):
                continue
            near = lines[max(node.lineno - 4, 0) : node.lineno]
            if not any("#" in line for line in near):
                hidden.append(f"{path.name}:{node.lineno}")
    assert not hidden, hidden
