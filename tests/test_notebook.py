"""experiments/gg_analysis.ipynb executes on a tiny run (nbclient)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.test_evaluate_analyze import make_tiny_run

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOK = Path(__file__).resolve().parents[1] / "experiments" / "gg_analysis.ipynb"


def test_notebook_executes(tmp_path_factory, tmp_path, monkeypatch):
    run = make_tiny_run(tmp_path_factory.mktemp("tiny_run"))
    out = tmp_path / "figures"
    monkeypatch.setenv("A4WD_RUN", str(run))
    monkeypatch.setenv("A4WD_COMPARE", "")
    monkeypatch.setenv("A4WD_OUT", str(out))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=300,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOK.parent)}},
    )
    client.execute()
    report = json.loads((out / "analysis.json").read_text())
    assert (out / "gg.png").exists()
    assert report["sources"][0]["path"].startswith(str(run))
