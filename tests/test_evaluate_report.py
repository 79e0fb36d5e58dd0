"""evaluate and report end to end on a tiny training run (shared by the notebook)."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from a4wd_jax import analysis, evaluate, report, train
from a4wd_jax import config as cfg
from a4wd_jax import track as trk

_RUNS: dict[str, Path] = {}


def make_tiny_run(base: Path) -> Path:
    """A 2-iteration tiny run on a 388 m oval, built once per test session."""
    if "run" not in _RUNS:
        oval = base / "oval"
        trk.save_table(trk.stadium(100.0, 30.0, 12.0), oval, {"source": "test oval"})
        config = cfg.preset(
            "tiny",
            track=str(oval.with_suffix(".npz")),
            finish_distance=300.0,
            time_limit=20.0,
            total_steps=256,
            eval_every=256,
        )
        train.train(config, base / "run", progress=False)
        _RUNS["run"] = base / "run"
    return _RUNS["run"]


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Path:
    return make_tiny_run(tmp_path_factory.mktemp("tiny_run"))


@pytest.fixture(scope="module")
def evaluated(tiny_run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("evaluation")
    assert evaluate.main([str(tiny_run), "--laps", "2", "--out", str(out)]) == 0
    return out


def test_evaluate_writes_telemetry_and_summary(tiny_run, evaluated):
    summary = json.loads((evaluated / "summary.json").read_text())
    assert summary["env_steps"] == 256 and summary["car"] == "active"
    assert len(summary["laps"]) == 2
    for row in summary["laps"]:
        for key in (
            "finished",
            "lap_time",
            "distance",
            "reason",
            "steps",
            "top_speed",
            "peak_combined_g",
        ):
            assert key in row
    lap = dict(np.load(evaluated / "lap_0.npz"))
    assert lap["time"].shape == (summary["laps"][0]["steps"],)
    assert lap["wheel_speed"].shape[1:] == (4,)
    assert summary["laps"][0]["top_speed"] == pytest.approx(float(lap["speed"].max()))
    # The restored parameters are the trained ones: the lap equals the training's
    # own deterministic evaluation at the final step (same parameters, same key).
    (last,) = sorted((tiny_run / "evals").glob("step_*.npz"))[-1:]
    ref = dict(np.load(last))
    for key in ("x", "y", "speed", "drive_torque"):
        np.testing.assert_array_equal(lap[key], ref[key])


def test_evaluate_without_checkpoint_fails_cleanly(tmp_path, capsys):
    assert evaluate.main([str(tmp_path)]) == 2
    assert "config.json" in capsys.readouterr().err


def test_a_first_trainer_checkpoint_is_refused_with_the_conversion_command(
    tiny_run, tmp_path
):
    run = tmp_path / "old_run"
    run.mkdir()
    (run / "config.json").write_text((tiny_run / "config.json").read_text())
    (run / "checkpoint.npz").write_bytes(b"leaves by position")
    with pytest.raises(ValueError, match="convert_checkpoints.py"):
        evaluate.restore(run, "latest")
    assert (run / "checkpoint.npz").read_bytes() == b"leaves by position"  # kept


def test_report_writes_every_figure_and_field(tiny_run, evaluated, tmp_path):
    run_copy = tmp_path / "run"
    run_copy.mkdir()
    for name in ("config.json", "metrics.csv"):
        (run_copy / name).write_text((tiny_run / name).read_text())
    (run_copy / "evaluation").mkdir()
    (run_copy / "evaluation" / "lap_0.npz").write_bytes(
        (evaluated / "lap_0.npz").read_bytes()
    )
    out = tmp_path / "analysis"
    code = report.main(
        [
            str(run_copy),
            "--compare",
            str(tiny_run),
            "--labels",
            "evaluated",
            "training eval",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    written = json.loads((out / "analysis.json").read_text())
    for key in (
        "sources",
        "turn_table",
        "phase_thresholds",
        "runs",
        "phase_gain_percent",
        "learning_curve",
        "figures",
    ):
        assert key in written
    for run in written["runs"].values():
        assert set(run) == {
            "lap",
            "gg_envelope",
            "phases",
            "turns",
            "groups",
            "wheels",
            "torque_vectoring",
            "findings",
        }
        assert tuple(run["findings"]) == analysis.FINDING_KEYS
        assert set(run["phases"]) == set(analysis.PHASES)
        assert run["gg_envelope"]["area"] >= 0.0
    # Both sources drive the same lap (the same compiled evaluation program): zero
    # gain wherever a phase has samples. The gain's formula is checked by hand in
    # tests/test_analysis.py::test_phase_gain_by_hand.
    (gain,) = written["phase_gain_percent"].values()
    for v in gain.values():
        assert v["mean"] is None or v["mean"] == pytest.approx(0.0)
    assert [t["label"] for t in written["turn_table"]] == ["C1", "C2"]
    curve = written["learning_curve"]["evaluated"]
    assert curve["env_steps"] == 256
    pngs = sorted(out.rglob("*.png"))
    names = {p.name for p in pngs}
    for name in ("gg.png", "phases.png", "learning_curve.png"):
        assert name in names
    assert any(n.startswith("lap_") for n in names)
    assert any(n.startswith("map_speed_") for n in names)
    assert any(n.startswith("map_torque_") for n in names)
    listed = [written["figures"][k] for k in written["figures"]]
    flat = [p for v in listed for p in (v if isinstance(v, list) else [v])]
    assert sorted(Path(p) for p in flat) == pngs
    for p in pngs:
        img = mpimg.imread(p)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300, p
        assert img.std() > 0.01, p  # not a blank canvas


def test_a_run_stands_for_its_own_lap_then_the_committed_best_lap(tmp_path):
    """`report` and the notebook take a campaign run directory as committed: its
    `evaluation/best/lap_0.npz`; a user's own `evaluate` lap comes first."""
    import shutil

    run = tmp_path / "run"
    with pytest.raises(FileNotFoundError, match="evaluation/best/lap_0.npz"):
        report._latest_lap(run)
    lap = (
        Path(__file__).resolve().parents[1]
        / "experiments/results/campaign/passive_clipped_gaussian_s2/evaluation/best"
    )
    (run / "evaluation" / "best").mkdir(parents=True)
    shutil.copy(lap / "lap_0.npz", run / "evaluation" / "best" / "lap_0.npz")
    assert report._latest_lap(run) == run / "evaluation" / "best" / "lap_0.npz"
    shutil.copy(lap / "lap_0.npz", run / "evaluation" / "lap_0.npz")
    assert report._latest_lap(run) == run / "evaluation" / "lap_0.npz"


def test_seed_curves_draw_references_marks_and_a_given_title(tmp_path, monkeypatch):
    """One run per car (the long runs' figure): its own laps as the line, broken
    where a lap did not finish; the car's reference laps as horizontal lines; a
    mark as a vertical line on both panels; the title given."""
    drawn = []
    monkeypatch.setattr(report, "_save", lambda fig, path: drawn.append(fig) or path)
    steps = [1.0, 2.0, 3.0]
    band = {
        "lap_time": analysis.seed_band([(steps, [90.0, np.inf, 88.0])]),
        "distance": analysis.seed_band([(steps, [3900.0, 1200.0, 3900.0])]),
    }
    report.fig_seed_curves(
        {"active": band},
        tmp_path / "f.png",
        {"active": {"QSS": 73.75}},
        title="one run per car",
        marks={"resumed": 2.5},
    )
    ax_t, ax_d = drawn[0].axes
    assert ax_t.get_title() == "one run per car"
    lines = {ln.get_label(): ln for ln in ax_t.get_lines()}
    np.testing.assert_array_equal(
        lines["active (1 seed)"].get_ydata(), [90, np.nan, 88]
    )
    assert list(lines["active QSS"].get_ydata()) == [73.75, 73.75]
    for ax in (ax_t, ax_d):
        assert [2.5, 2.5] in [list(ln.get_xdata()) for ln in ax.get_lines()]
    assert "resumed" in [t.get_text() for t in ax_t.texts]
    report.plt.close(drawn[0])
