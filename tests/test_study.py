"""The study script's summaries (experiments/study.py): the selection criterion, a
run's milestones and the campaign's verdicts, on made-up runs worked out by hand."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

STUDY = Path(__file__).resolve().parents[1] / "experiments" / "study.py"


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("study", STUDY)
    module = importlib.util.module_from_spec(spec)
    sys.modules["study"] = module  # its dataclass looks its module up
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("study", None)


def _run(best=math.nan, dist=3900.0, steps=20, budget=20):
    return {
        "best_lap": best,
        "max_distance": dist,
        "env_steps": steps,
        "budget": budget,
    }


def test_selection_criterion_orders_by_median_lap_then_laps_then_distance(study):
    inf = math.inf
    # Median of (90, 95, inf, inf) is inf: ties with a no-lap option on rule 1.
    two_laps = [_run(90), _run(95), _run(dist=3000), _run(dist=2000)]
    one_lap = [_run(80), _run(dist=3800), _run(dist=3800), _run(dist=3800)]
    none = [_run(dist=3900)] * 4
    three = [_run(99), _run(98), _run(97), _run(dist=100)]
    assert study.score(two_laps) == (inf, -2, -(3900 + 3000) / 2)
    assert study.score(three) == (98.5, -3, -(3900 + 3900) / 2)
    ranked = sorted(
        {"two": two_laps, "one": one_lap, "none": none, "three": three}.items(),
        key=lambda kv: study.score(kv[1]),
    )
    assert [k for k, _ in ranked] == ["three", "two", "one", "none"]


def _write_run(folder: Path, rows, evals, config):
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(config))
    keys = list(rows[0])
    text = (
        ",".join(keys)
        + "\n"
        + "".join(",".join(str(r[k]) for k in keys) + "\n" for r in rows)
    )
    (folder / "metrics.csv").write_text(text)
    (folder / "evals").mkdir()
    (folder / "evals" / "summary.jsonl").write_text(
        "".join(json.dumps(e) + "\n" for e in evals)
    )


def test_run_summary_milestones_and_wall_time_by_hand(tmp_path, study):
    # Four iterations of 1000 env steps at 100 env steps/s (10 s each); a pause of
    # an hour between the 2nd and the 3rd (a new session) counts as 10 s.
    rows = []
    for i, (wall, laps, best) in enumerate(
        [(10, 0, "nan"), (20, 1, 101.5), (3620, 0, "nan"), (3630, 2, 99.0)], start=1
    ):
        rows.append(
            {
                "iteration": i,
                "env_steps": 1000 * i,
                "laps_explored": laps,
                "lap_time_explored_best": best,
                "env_steps_per_s": 100.0,
                "wall_time": wall,
            }
        )
    evals = [
        {"env_steps": 2000, "finished": False, "lap_time": None, "distance": 1500.0},
        {"env_steps": 3000, "finished": True, "lap_time": 95.0, "distance": 3900.0},
        {"env_steps": 4000, "finished": True, "lap_time": 93.0, "distance": 3900.0},
    ]
    config = {"car": "active", "seed": 2, "total_steps": 4000, "skid_factor": 0.3}
    _write_run(tmp_path / "r", rows, evals, config)
    r = study.run_summary(tmp_path / "r")
    assert r["skid_factor"] == 0.3 and r["env_steps"] == 4000
    assert r["policy_dist"] == "unclipped_gaussian"  # no policy_dist: the first trainer
    assert r["best_lap"] == 93.0 and r["best_lap_steps"] == 4000
    assert r["final_lap"] == 93.0 and r["max_distance"] == 3900.0
    assert r["first_sampled_steps"] == 2000
    assert r["first_sampled_minutes"] == pytest.approx(20 / 60)
    assert r["first_det_steps"] == 3000
    assert r["first_det_minutes"] == pytest.approx(30 / 60)  # the pause left out
    assert r["wall_minutes"] == pytest.approx(40 / 60)
    assert r["best_sampled_lap"] == 99.0


def test_median_range_and_machines(tmp_path, study):
    assert study._median_range([3.0, None, 1.0, math.nan, 2.0]) == (
        "2.00 [1.00, 3.00] (3)"
    )
    assert study._median_range([math.inf, None]) == "-"
    (tmp_path / "chunks.jsonl").write_text(
        json.dumps(
            {
                "cpu": "X",
                "cores": 1,
                "load_start": [1.5, 0, 0],
                "load_end": [2.25, 0, 0],
            }
        )
        + "\n"
        + json.dumps(
            {"cpu": "X", "cores": 1, "load_start": [0.5, 0, 0], "load_end": [2.0, 0, 0]}
        )
        + "\n"
    )
    assert study.chunk_machines(tmp_path) == "X x1, load 0.5-2.2"
    assert study.chunk_machines(tmp_path / "none") == "-"


def _lap(**findings):
    wheels = {
        "four_wheel_braking": findings.pop("four", math.nan),
        "decel_p95": findings.pop("decel", math.nan),
        "yaw_moment": {"corr_total": findings.pop("corr", math.nan)},
    }
    return {"findings": findings, "wheels": wheels}


def test_findings_verdicts_by_hand(study):
    # Active laps faster in the median (90 < 92; one passive seed never lapped: inf).
    by_car = {
        "active": [
            {"best_lap": 91.0, "first_sampled_steps": 5e6, "first_det_steps": 9e6},
            {"best_lap": 89.0, "first_sampled_steps": 6e6, "first_det_steps": 8e6},
        ],
        "passive": [
            {"best_lap": 92.0, "first_sampled_steps": 7e6, "first_det_steps": 6e6},
            {
                "best_lap": math.nan,
                "first_sampled_steps": None,
                "first_det_steps": None,
            },
        ],
    }
    common = dict(mid_corner_net_inside=50.0, mid_corner_net_outside=200.0)
    laps = {
        "active": [
            _lap(
                entry_g=1.30,
                mid_corner_steer_deg=5.0,
                inside_rear_braking=0.3,
                corner_drive_inside=100.0,
                corner_drive_outside=300.0,
                medium_brake_rear_share=0.6,
                four=0.9,
                decel=1.8,
                corr=0.7,
                **common,
            ),
            _lap(
                entry_g=1.20,
                mid_corner_steer_deg=6.0,
                inside_rear_braking=0.1,
                corner_drive_inside=100.0,
                corner_drive_outside=300.0,
                medium_brake_rear_share=0.7,
                four=0.7,
                decel=1.6,
                corr=0.5,
                **common,
            ),
        ],
        "passive": [
            _lap(
                entry_g=1.00,
                mid_corner_steer_deg=8.0,
                inside_rear_braking=0.1,
                medium_brake_rear_share=0.27,
                decel=1.5,
            ),
        ],
    }
    lines = study.findings_lines(by_car, laps)
    assert len(lines) == 5
    # (1) median of (91, 89) = 90 against median of (92, inf) = inf.
    assert "active 90.00 s, passive - s" in lines[0] and "**confirmed**" in lines[0]
    # (2) median entry g 1.25 against 1.00: +25.0 %.
    assert "gain +25.0 %" in lines[1] and "**confirmed**" in lines[1]
    # (3) steer 5.5 < 8; inside 50 < outside 200; inside-rear 0.2 > 0.1.
    assert "steer active 5.50 deg" in lines[2] and "**confirmed**" in lines[2]
    # (4) the passive car has no drive numbers needed; rear share 0.65 > 0.5, > 0.27.
    assert "active 0.650, passive 0.270" in lines[3] and "**confirmed**" in lines[3]
    # (5) passive's first sampled lap (7 M) came after its first deterministic (6 M).
    assert "active 5.5 M against 8.5 M; passive 7.0 M against 6.0 M" in lines[4]
    assert "**not confirmed**" in lines[4]
    # A gain below half the study's 25 % is not a confirmation.
    laps["passive"][0]["findings"]["entry_g"] = 1.15
    assert "**not confirmed**" in study.findings_lines(by_car, laps)[1]
    # Without laps of a car the comparisons are not measurable, not failed.
    empty = study.findings_lines(by_car, {"active": laps["active"], "passive": []})
    assert "**not measurable yet**" in empty[1] and "**not measurable yet**" in empty[2]

    for car, rs in by_car.items():
        for seed, r in enumerate(rs):
            r.update(car=car, seed=seed)
    by_car["active"][0]["best_now"] = {"finished": True}
    by_car["active"][1]["best_now"] = None
    for r in by_car["passive"]:
        r["best_now"] = {"finished": False}
    t = study.targets_lines(by_car, laps)
    assert "wheels: 0.800 (target >= 0.8)" in t[0]  # median of 0.9 and 0.7
    assert "active 1.700 g, passive 1.500 g" in t[0]
    assert "correlation +0.600" in t[1]
    assert "active s0: yes; active s1: no; passive s0: no; passive s1: no" in t[2]
