"""experiments/gg_analysis.ipynb executes on a tiny run (nbclient)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.test_evaluate_report import make_tiny_run

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOK = Path(__file__).resolve().parents[1] / "experiments" / "gg_analysis.ipynb"


def _execute(out: Path) -> dict:
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=300,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOK.parent)}},
    )
    client.execute()
    assert (out / "gg.png").exists()
    return json.loads((out / "analysis.json").read_text())


def test_notebook_executes_on_a_tiny_run(tmp_path_factory, tmp_path, monkeypatch):
    run = make_tiny_run(tmp_path_factory.mktemp("tiny_run"))
    monkeypatch.setenv("A4WD_RUN", str(run))
    monkeypatch.setenv("A4WD_COMPARE", "")
    monkeypatch.setenv("A4WD_OUT", str(tmp_path / "figures"))
    report = _execute(tmp_path / "figures")
    assert report["sources"][0]["path"].startswith(str(run))


def test_notebook_defaults_are_in_the_repository(tmp_path, monkeypatch):
    """A fresh clone runs the notebook as it is: its default runs are committed."""
    for name in ("A4WD_RUN", "A4WD_COMPARE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("A4WD_OUT", str(tmp_path / "figures"))
    report = _execute(tmp_path / "figures")
    results = NOTEBOOK.parent / "results"
    paths = [s["path"] for s in report["sources"]]
    assert paths[0].startswith(str(results / "cpu_active_s0"))
    assert paths[1].startswith(str(results / "cpu_passive_s0"))
