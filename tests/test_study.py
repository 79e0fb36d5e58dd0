"""The study script's summaries (experiments/study.py): the selection criterion, a
run's milestones and the campaign's verdicts, on made-up runs worked out by hand."""

import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from a4wd_jax.rundir import BEST_POLICY, LATEST_POLICY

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
    with open(tmp_path / "chunks.jsonl", "a") as f:  # a chunk that names its CPU's kind
        f.write(json.dumps({"cpu": "X", "cpu_id": "family 26, AVX-512", "cores": 1}))
    assert study.chunk_machines(tmp_path) == (
        "X (family 26, AVX-512) x1, X x1, load 0.5-2.2"
    )
    assert study.chunk_machines(tmp_path / "none") == "-"


def _lap(**findings):
    wheels = {
        "four_wheel_braking": findings.pop("four", math.nan),
        "decel_p95": findings.pop("decel", math.nan),
        "yaw_moment": {"corr_total": findings.pop("corr", math.nan)},
    }
    return {"findings": findings, "wheels": wheels}


def _runs(car, laps, sampled, det, steps=100):
    return [
        {
            "car": car,
            "seed": seed,
            "best_lap": lap,
            "first_sampled_steps": fs,
            "first_det_steps": fd,
            "env_steps": steps,
            "budget": 100,
            "best_now": {"finished": math.isfinite(lap)},
        }
        for seed, (lap, fs, fd) in enumerate(zip(laps, sampled, det, strict=True))
    ]


ACTIVE = dict(
    entry_g=1.25,
    mid_corner_steer_deg=5.5,
    mid_corner_net_inside=50.0,
    mid_corner_net_outside=200.0,
    inside_rear_braking=0.2,
    corner_drive_inside=100.0,
    corner_drive_outside=300.0,
    medium_brake_rear_share=0.65,
)
PASSIVE = dict(
    entry_g=1.00,
    mid_corner_steer_deg=8.0,
    inside_rear_braking=0.0,
    medium_brake_rear_share=0.27,
)


def _evidence(study, active=None, passive=None, steps=100):
    nan = math.nan
    by_car = {
        # Medians: best laps 90 (89, 90, 91); first sampled 6 M, first det. 9 M.
        "active": _runs(
            "active", [91.0, 89.0, 90.0], [5e6, 6e6, 7e6], [9e6, 8e6, 10e6]
        ),
        # Best laps (92, inf, 93): median 93; first sampled 7 M after det. 6 M.
        "passive": _runs(
            "passive", [92.0, nan, 93.0], [7e6, 8e6, 6e6], [6e6, None, 5e6], steps
        ),
    }
    a = [
        _lap(**{**ACTIVE, **(active or {})}, four=f, decel=d, corr=c)
        for f, d, c in ((0.9, 1.8, 0.7), (0.7, 1.6, 0.5), (0.8, 1.7, 0.6))
    ]
    b = [_lap(**{**PASSIVE, **(passive or {})}, decel=1.5) for _ in range(3)]
    return study.Evidence(by_car, {"active": a, "passive": b})


def test_findings_verdicts_by_hand(study):
    lines = study.findings_lines(_evidence(study))
    assert lines[0].startswith("Evidence: active 3 of 3 runs complete, 3 analysed laps")
    f1, f2, f3, f4, f5 = lines[2:]
    assert "active 90.00 s, passive 93.00 s" in f1 and "**confirmed**" in f1
    assert "gain +25.0 %" in f2 and "**confirmed**" in f2
    assert "steer active 5.50 deg" in f3 and "**confirmed**" in f3
    assert "active 0.650, passive 0.270" in f4 and "**confirmed**" in f4
    # Passive: first sampled (6, 7, 8) M -> 7 M; first det. (6, inf, 5) M -> 6 M.
    assert "active 6.0 M against 9.0 M; passive 7.0 M against 6.0 M" in f5
    assert "**not confirmed**" in f5


@pytest.mark.parametrize(
    "line, active, passive",
    [
        (3, {"entry_g": 1.10}, {}),  # +10 %: less than half the study's 25 %
        (4, {"mid_corner_steer_deg": 8.5}, {}),  # more steering than passive
        (4, {"mid_corner_net_inside": 250.0}, {}),  # inside above outside
        (4, {}, {"inside_rear_braking": 0.3}),  # passive's inside rear brakes more
        (5, {"corner_drive_inside": 400.0}, {}),  # inside wheels drive harder
        (5, {"medium_brake_rear_share": 0.45}, {}),  # front-biased
        (5, {}, {"medium_brake_rear_share": 0.7}),  # no more rear-biased than passive
    ],
)
def test_each_clause_of_a_finding_can_fail(study, line, active, passive):
    lines = study.findings_lines(_evidence(study, active, passive))
    assert "**not confirmed**" in lines[line], lines[line]


def test_verdicts_are_provisional_until_every_run_is_complete(study):
    ev = _evidence(study)
    ev.by_car["passive"][1]["env_steps"] = 50  # the seed without a lap: half-way
    lines = study.findings_lines(ev)
    assert "passive 2 of 3 runs complete" in lines[0]
    # Medians over the complete runs: passive (92, 93) -> 92.5, not (92, inf, 93).
    assert "active 90.00 s, passive 92.50 s" in lines[2]
    assert "*provisionally confirmed*" in lines[2]
    assert "**" not in lines[2]
    # No complete run of a car: nothing to compare.
    for r in ev.by_car["passive"]:
        r["env_steps"] = 50
    lines = study.findings_lines(ev)
    assert "**not measurable yet**" in lines[2]
    assert "passive" not in lines[6].split(":")[1]  # (5) names only the active car
    # Two of three analysed active laps: (2)-(4) provisional, (1) and (5) not.
    full = _evidence(study)
    few = study.Evidence(full.by_car, {**full.laps, "active": full.laps["active"][:2]})
    lines = study.findings_lines(few)
    assert "**confirmed**" in lines[2]
    assert all("*provisionally" in lines[i] for i in (3, 4, 5))
    # Without any analysed lap of a car, (2)-(4) are not measurable.
    none = study.Evidence(full.by_car, {**full.laps, "passive": []})
    lines = study.findings_lines(none)
    assert all("**not measurable yet**" in lines[i] for i in (3, 4, 5))


def test_targets_lines_by_hand(study):
    ev = _evidence(study)
    ev.by_car["passive"][1]["best_now"] = None  # no best policy at all
    t = study.targets_lines(ev)
    assert "wheels: 0.800 (target >= 0.8)" in t[0]  # median of 0.9, 0.7, 0.8
    assert "active 1.700 g, passive 1.500 g" in t[0]
    assert "correlation +0.600" in t[1]
    assert "active s0: yes; active s1: yes; active s2: yes; passive s0: yes; " in t[2]
    assert "passive s1: no; passive s2: yes" in t[2]


def test_policy_lap_is_evaluated_once_per_policy_config_and_code(
    study, tmp_path, monkeypatch
):
    import a4wd_jax.evaluate

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    assert study.policy_lap(run, "best") is None  # no best policy exported
    (run / "best_policy.msgpack").write_bytes(b"policy 1")
    calls = []

    def fake_evaluate(run_dir, checkpoint, out):
        calls.append(checkpoint)
        out.mkdir(parents=True)
        (out / "lap_0.npz").write_bytes(b"")
        (out / "summary.json").write_text("{}")
        return {"laps": [{"finished": True, "lap_time": math.nan}]}

    monkeypatch.setattr(a4wd_jax.evaluate, "evaluate", fake_evaluate)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    monkeypatch.setattr(study, "_ISA_PINNED", True)
    with pytest.raises(RuntimeError, match="xla_cpu_max_isa=AVX2"):
        study.policy_lap(run, "best")  # the flag is not in XLA_FLAGS
    monkeypatch.setenv("XLA_FLAGS", study.EVAL_XLA_FLAGS)
    monkeypatch.setattr(study, "_ISA_PINNED", False)
    with pytest.raises(RuntimeError, match="pin_eval_isa"):
        study.policy_lap(run, "best")  # set, but not by pin_eval_isa before the backend
    assert calls == []
    monkeypatch.setattr(study, "_ISA_PINNED", True)
    monkeypatch.setenv(
        "XLA_FLAGS", f"--xla_cpu_multi_thread_eigen=false {study.EVAL_XLA_FLAGS}"
    )
    first = study.policy_lap(run, "best")
    assert calls == ["best"] and first["laps"][0]["lap_time"] is None  # JSON-safe
    assert first["run_dir"] == str(run.resolve())  # outside the repository: absolute
    assert not (run / "evaluation" / "best.tmp").exists()
    assert study.policy_lap(run, "best") == first and calls == ["best"]  # cached
    (run / "config.json").write_text('{"seed": 1}')
    study.policy_lap(run, "best")
    (run / "best_policy.msgpack").write_bytes(b"policy 2")
    study.policy_lap(run, "best")
    assert calls == ["best"] * 3  # a new config, then a new policy: evaluated again
    (run / "evaluation" / "best" / "lap_0.npz").unlink()
    study.policy_lap(run, "best")
    assert len(calls) == 4  # the lap file lost: evaluated again
    monkeypatch.setattr(study, "EVAL_XLA_FLAGS", "--xla_cpu_max_isa=AVX")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX")
    study.policy_lap(run, "best")
    assert len(calls) == 5  # another pinned ISA: evaluated again


def test_pin_eval_isa_adds_the_flag_once_and_only_before_the_backend_starts(study):
    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()  # this process's backend is running
    with pytest.raises(RuntimeError, match="already initialised"):
        study.pin_eval_isa()
    code = (
        "import os, sys; sys.path.insert(0, 'experiments'); import study; "
        "os.environ['XLA_FLAGS'] = "
        "'--xla_cpu_max_isa=AVX --xla_cpu_multi_thread_eigen=false'; "
        "study.pin_eval_isa(); study.pin_eval_isa(); print(os.environ['XLA_FLAGS'])"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = (
        subprocess.run(
            [sys.executable, "-c", code],
            cwd=study.REPO,
            env=env,
            check=True,
            capture_output=True,
            text=True,
        )
        .stdout.strip()
        .splitlines()[-1]
    )
    # another ISA replaced, the other flags kept, the pin added once
    assert out == "--xla_cpu_multi_thread_eigen=false --xla_cpu_max_isa=AVX2"


def test_median_seed_lap_is_picked_per_car(study, tmp_path):
    def run(car, seed, lap, steps=100):
        d = tmp_path / f"{car}{seed}"
        (d / "evaluation" / "best").mkdir(parents=True)
        (d / "evaluation" / "best" / "lap_0.npz").write_bytes(b"")
        finished = math.isfinite(lap)
        return {
            "car": car,
            "seed": seed,
            "dir": d,
            "best_now": {"finished": finished, "lap_time": lap},
            "env_steps": steps,
            "budget": 100,
        }

    by_car = {
        "active": [
            run("active", 0, 90.0),
            run("active", 1, 88.0),
            run("active", 2, 92.0),
        ],
        "passive": [
            run("passive", 0, math.nan),
            run("passive", 1, 95.0),
            run("passive", 2, 93.0),
        ],
        "fixed_split": [
            run("fixed_split", 0, math.nan),
            run("fixed_split", 1, 85.0, 50),
        ],
    }
    picks = study.median_seed_laps(study.Evidence(by_car, {}))
    # active: (88, 90, 92) -> 90, seed 0; passive: two finished -> the faster, seed 2;
    # fixed split: its one finished lap belongs to a run not complete.
    assert {c: s for c, (s, _) in picks.items()} == {"active": 0, "passive": 2}
    assert (
        picks["active"][1] == tmp_path / "active0" / "evaluation" / "best" / "lap_0.npz"
    )


def test_committed_evaluations_belong_to_the_code_that_would_redrive_them(study):
    """Every committed re-evaluation of a run's policy (``evaluation/<which>/``) was
    made by the policy, config and evaluation code it is stored with: a change to
    the simulator or the evaluation cannot land without ``python
    experiments/study.py summarize --write`` re-driving the committed policies.
    Hashes only (no lap is driven)."""
    summaries = sorted(study.RESULTS.glob("*/*/evaluation/*/summary.json"))
    assert summaries, "no committed evaluation found"
    stale = []
    for path in summaries:
        export_dir, which = path.parents[2], path.parent.name
        name = BEST_POLICY if which == "best" else LATEST_POLICY
        key = study.eval_key(export_dir, export_dir / name)
        if json.loads(path.read_text()).get("eval_key") != key:
            stale.append(str(path.relative_to(study.REPO)))
    assert not stale, (
        "committed evaluations made by other code (run `python experiments/study.py "
        f"summarize --write`): {stale}"
    )


def test_qss_laps_of_the_levers_criterion_are_results_section_2s(study):
    """The criterion's denominators are the QSS standing laps that
    experiments/references_table.py wrote into RESULTS.md §2 (one table per car)."""
    text = (study.REPO / "experiments" / "RESULTS.md").read_text()
    section = text.split("## 2. References", 1)[1].split("\n## 3.", 1)[0]
    found = {}
    for block in section.split("### ")[1:]:
        name = {"active": "active", "passive": "passive", "fixed-split": "fixed_split"}
        car = name[block.split()[0]]
        line = next(x for x in block.splitlines() if "QSS standing-start lap" in x)
        found[car] = float(line.split("|")[2].strip().split()[0])
    assert found == study.QSS_STANDING
    refs = study.reference_laps(["active"])["active"]
    assert refs["QSS"] == 73.75 and 70.0 < refs["classical"] < 90.0


def test_levers_criterion_by_hand(study):
    """RESULTS.md §4: the median over runs of best median lap / QSS lap (no lap:
    infinitely slow), then more runs with a lap, then the furthest distance."""

    def run(ratio, dist=3900.0):
        return {"ratio": ratio, "max_distance": dist}

    inf = math.inf
    a = [run(1.10), run(1.12), run(inf, 2000.0), run(1.08)]  # median 1.11
    b = [run(1.05), run(inf, 600.0), run(inf, 700.0), run(1.20)]  # median (1.2+inf)/2
    c = [run(1.10), run(1.12), run(1.11), run(1.13)]  # median 1.115
    assert study.lever_score(a)[0] == pytest.approx(1.11)
    assert math.isinf(study.lever_score(b)[0])
    assert sorted([b, c, a], key=study.lever_score) == [a, c, b]
    # Equal medians: more runs with a lap first, then the furthest distance.
    d = [run(1.10), run(1.10), run(inf, 3000.0), run(1.10)]
    e = [run(1.10), run(1.10), run(1.10), run(1.10)]
    assert sorted([d, e], key=study.lever_score) == [e, d]
    # No laps at all: the furthest median distance first (1200 m against 2000 m).
    g = [run(inf, 1000.0), run(inf, 1200.0), run(inf, 1500.0)]
    h = [run(inf, 2000.0), run(inf, 2500.0), run(inf, 600.0)]
    assert sorted([g, h], key=study.lever_score) == [h, g]


def test_levers_runs_cover_every_car_and_seed_per_option(study):
    runs = study.levers_runs(1000)
    assert len(runs) == len(study.LEVERS) * 6
    names = [r.name for r in runs]
    assert names[:6] == [
        "gsde_active_s0",
        "gsde_passive_s0",
        "gsde_fixed_split_s0",
        "gsde_active_s1",
        "gsde_passive_s1",
        "gsde_fixed_split_s1",
    ]
    for r in runs:
        option = r.name.split("_")[0]
        assert {k: r.overrides[k] for k in study.LEVERS[option]} == study.LEVERS[option]
        assert r.overrides["total_steps"] == 1000


def test_levers_workers_split_the_runs(study, capsys):
    """`--worker I/N` trains every N-th run from the I-th: two workers' lists are
    disjoint and together the whole stage, in its order."""
    listed = []
    for worker in ("0/2", "1/2"):
        assert study.main(["levers", "--list", "--worker", worker]) == 0
        out = capsys.readouterr().out
        listed.append([line.split(":")[0] for line in out.splitlines() if ":" in line])
    every = [r.name for r in study.levers_runs(study.LEVERS_BUDGET)]
    assert listed[0] == every[0::2] and listed[1] == every[1::2]
    assert sorted(listed[0] + listed[1]) == sorted(every)
    with pytest.raises(SystemExit):
        study.main(["levers", "--list", "--worker", "2/2"])


def test_stale_lap_figures_are_dropped_and_drawn_ones_kept(study, tmp_path):
    (tmp_path / "turns").mkdir()
    drawn = [tmp_path / "gg.png", tmp_path / "lap_PPO_passive_s2.png"]
    turn = tmp_path / "turns" / "T1.png"
    stale = [tmp_path / "lap_PPO_active_s2.png", tmp_path / "turns" / "T9.png"]
    for f in [*drawn, turn, *stale]:
        f.write_bytes(b"png")
    (tmp_path / "analysis.json").write_text("{}")
    figures = {
        "gg": str(drawn[0]),
        "lap_PPO_passive_s2": str(drawn[1]),
        "turns": [str(turn)],
    }
    assert study.drop_stale_figures(tmp_path, figures) == sorted(stale)
    assert all(f.exists() for f in [*drawn, turn, tmp_path / "analysis.json"])
    assert not any(f.exists() for f in stale)


def test_every_committed_run_keeps_the_config_its_stage_gives_it(study):
    """A change of the preset's defaults (the levers stage widened the cpu trunk)
    must not change what a committed run's stage asks for: a resume compares the
    two and refuses a difference."""
    from a4wd_jax import config as cfg

    stages = (
        study.select_runs(20_000_000),
        study.campaign_runs(100_000_000, "clipped_gaussian", False, study.LEVERS_CARS),
        study.levers_runs(study.LEVERS_BUDGET),
        study.campaign2_runs(study.CAMPAIGN2_BUDGET, study.LEVERS_CARS),
    )
    checked = {}
    for runs in stages:
        for r in runs:
            path = study.RESULTS / r.stage / r.name / "config.json"
            if path.exists():
                saved = cfg.TrainConfig.from_json(path.read_text())
                assert saved == cfg.preset("cpu", **r.overrides).validate(), r.name
                checked[r.stage] = checked.get(r.stage, 0) + 1
    if not (study.RESULTS / "levers").exists():
        pytest.skip("no committed results in this checkout")
    # (every run of the three earlier stages is committed)
    assert checked["select"] == 24 and checked["campaign"] == 12
    assert checked["levers"] >= 29


def test_campaign2_is_every_car_and_seed_on_the_preset_as_it_is(study):
    from a4wd_jax import config as cfg

    runs = study.campaign2_runs(5000, ("active", "passive"))
    assert [r.name for r in runs] == [
        f"{car}_clipped_gaussian_s{seed}"
        for seed in (0, 1, 2)
        for car in ("active", "passive")
    ]
    for r in runs:
        assert r.stage == "campaign2"
        assert set(r.overrides) == {"car", "seed", "total_steps"}
        c = cfg.preset("cpu", **r.overrides)
        assert c.trunk == (256, 256) and c.value_layers == (256,)
    old = study.campaign_runs(5000, "clipped_gaussian", False, ("active",))
    assert all(cfg.preset("cpu", **r.overrides).trunk == (128, 128) for r in old)


def test_long_runs_continue_campaign2_seed_0_of_two_cars(study, tmp_path, monkeypatch):
    """A long run starts from its campaign2 run's final checkpoint (kept by that
    run's export when complete), and refuses to start before that run is complete."""
    monkeypatch.setattr(study, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(study, "RUNS", tmp_path / "runs")
    runs = study.long_runs(500)
    assert [(r.overrides["car"], r.overrides["seed"]) for r in runs] == [
        ("active", 0),
        ("passive", 0),
    ]
    base = study.continues(runs[0])
    assert base.stage == "campaign2" and base.name == runs[0].name
    assert base.overrides == dict(runs[0].overrides, total_steps=study.CAMPAIGN2_BUDGET)
    others = study.campaign2_runs(study.CAMPAIGN2_BUDGET, study.LEVERS_CARS)
    kept = [r.name for r in others if study.continued(r)]
    assert kept == ["active_clipped_gaussian_s0", "passive_clipped_gaussian_s0"]

    # The campaign2 run, complete: its export keeps the checkpoint.
    src = study.RUNS / "campaign2" / base.name
    src.mkdir(parents=True)
    for name in (*study.KEEP, *study.RESUME):
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        (src / name).write_text(name)
    budget = study.CAMPAIGN2_BUDGET
    (src / "metrics.csv").write_text(f"iteration,env_steps\n1,{budget // 2}\n")
    study.export(base, complete=True)
    exported = study.RESULTS / "campaign2" / base.name
    with pytest.raises(study.NotStartableError, match="not complete"):
        study.start_from_continued(runs[0])  # the export stops at half its budget
    (src / "metrics.csv").write_text(f"iteration,env_steps\n2,{budget}\n")
    study.export(base, complete=True)
    assert (exported / "checkpoint.msgpack").read_text() == "checkpoint.msgpack"
    assert study.start_from_continued(runs[0])
    started = study.RUNS / "long" / runs[0].name
    assert (started / "checkpoint.msgpack").read_text() == "checkpoint.msgpack"
    assert (started / "metrics.csv").read_text().endswith(f"2,{budget}\n")
    assert not study.start_from_continued(runs[0])  # started already: left alone
    # A run no long run continues drops its checkpoint when complete.
    other = next(r for r in others if not study.continued(r))
    (study.RUNS / "campaign2" / other.name).mkdir(parents=True)
    shutil.copytree(src, study.RUNS / "campaign2" / other.name, dirs_exist_ok=True)
    study.export(other, complete=True)
    assert not (
        study.RESULTS / "campaign2" / other.name / "checkpoint.msgpack"
    ).exists()


def _campaign_run(car, seed, lap, steps=100, skid=0.0):
    """A made-up campaign summary row (budget 100 env steps)."""
    return dict(
        car=car, seed=seed, best_lap=lap, env_steps=steps, budget=100,
        skid_factor=skid,
    )  # fmt: skip


def test_the_two_campaigns_side_by_side_by_hand(study):
    run = _campaign_run
    """Complete runs of seeds 0-2 at skid 0 only: median [min, max] (count) per car."""

    old = [
        run("active", 0, 91.0),
        run("active", 1, 88.0),
        run("active", 2, 89.0),
        run("active", 0, 80.0, skid=0.3),  # another tyre: not counted
        run("passive", 0, 85.0),
    ]
    new = [
        run("active", 0, 86.0),
        run("active", 1, 84.0, steps=60),  # not complete: not counted
        run("passive", 0, 83.5),
        run("passive", 1, 84.5),
    ]
    lines = study.campaign_comparison(old, new)
    assert (
        lines[2]
        == "| active | 89.00 [88.00, 91.00] (3) | 86.00 [86.00, 86.00] (1) | 73.75 |"
    )
    assert (
        lines[3]
        == "| passive | 85.00 [85.00, 85.00] (1) | 84.00 [83.50, 84.50] (2) | 75.01 |"
    )
    assert lines[4] == "| fixed_split | - | - | 74.38 |"


def test_the_long_stage_skips_a_run_whose_start_is_not_complete(
    study, tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(study, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(study, "RUNS", tmp_path / "runs")
    assert study.main(["long"]) == 0  # neither car's campaign2 run exists: both wait
    out = capsys.readouterr().out
    assert out.count("not started:") == 2
    assert not (tmp_path / "runs" / "long").exists()


def _long_run(study, folder, car, steps, evals, budget=500_000_000):
    """A made-up long run: one metrics row per env step count in ``steps``;
    ``evals``: (env steps, centre-line lap or None, median of 5 offset laps)."""
    rows = [
        dict(
            iteration=i, env_steps=s, laps_explored=0, lap_time_explored_best="nan",
            env_steps_per_s=1e6, wall_time=i * 70.0,
        )
        for i, s in enumerate(steps, start=1)
    ]  # fmt: skip
    evals = [
        dict(
            env_steps=s, finished=lap is not None, lap_time=lap, lap_time_median=med,
            distance=3900.0 if lap else 1000.0,
        )
        for s, lap, med in evals
    ]  # fmt: skip
    config = {"car": car, "seed": 0, "total_steps": budget}
    _write_run(folder, rows, evals, config)
    r = study.long_summary(folder)
    r.update(machine="-", best_robust=None)
    return r


M = 1_000_000


def test_long_runs_best_lap_by_milestone_and_the_cars_order_by_hand(study, tmp_path):
    """A milestone counts the evaluations up to the run's first iteration at or past
    it (where a budget of that size ends); the order of the cars compares the
    milestones both reached and the furthest env step both reached."""
    active = _long_run(
        study, tmp_path / "a", "active", [70 * M, 140 * M, 210 * M, 280 * M],
        [(70 * M, None, None), (140 * M, 90.0, 91.0), (210 * M, 88.0, 89.5),
         (280 * M, 88.5, 88.0)],
    )  # fmt: skip
    passive = _long_run(
        study, tmp_path / "p", "passive", [100 * M, 200 * M],
        [(100 * M, 86.0, 86.5), (200 * M, 87.0, 86.0)],
    )  # fmt: skip
    assert active["by"][100 * M] == dict(at=140 * M, lap=90.0, median=91.0)
    assert active["by"][200 * M] == dict(at=210 * M, lap=88.0, median=89.5)
    assert active["by"][300 * M] is None  # 280 M: not reached
    assert passive["by"][200 * M] == dict(at=200 * M, lap=86.0, median=86.0)
    assert active["so_far"] == dict(
        lap=88.0, lap_steps=210 * M, median=88.0, median_steps=280 * M
    )

    lines = study.long_table([active, passive])
    assert lines[2] == (
        "| active | 0 | 280.0 / 500 M | 90.00 (91.00) | 88.00 (89.50) | - | - | - | "
        "88.00 (210.0 M) | 88.00 (280.0 M) | -2.00 (-3.00) | - (-) | - |"
    )
    assert lines[3] == (
        "| passive | 0 | 200.0 / 500 M | 86.00 (86.50) | 86.00 (86.00) | - | - | - | "
        "86.00 (100.0 M) | 86.00 (200.0 M) | +0.00 (-0.50) | - (-) | - |"
    )
    order = study.long_order_lines([passive, active])
    assert order == [
        "The order of the cars, provisional (runs training):",
        "",
        "- by 100 M (active at 140.0 M, passive at 100.0 M): active - passive best "
        "det. lap +4.00 s (passive faster); "
        "best median of 5 offset laps +4.50 s (passive faster)",
        "- by 200 M (active at 210.0 M, passive at 200.0 M): active - passive best "
        "det. lap +2.00 s (passive faster); "
        "best median of 5 offset laps +3.50 s (passive faster)",
        # by 200 M of env steps the active car had only its 140 M evaluation (90.0,
        # 91.0); the passive car both of its own (86.0 and 86.0)
        "- by 200.0 M (the furthest both have reached): active - passive best det. "
        "lap +4.00 s (passive faster); best median of 5 offset laps +5.00 s "
        "(passive faster)",
    ]
    assert study.long_order_lines([active]) == [
        "The order of the cars: waits for both long runs."
    ]
    # A near tie keeps its sign visible: 1.1 ms, not "+0.00 s (passive faster)".
    assert study._lap_diff(81.2710, 81.2699) == "+0.001 s (passive faster)"
    assert study._lap_diff(81.27, 81.36) == "-0.09 s (active faster)"
    assert study._lap_diff(81.0, 81.0) == "+0.000 s (neither faster)"


def test_the_cars_order_is_final_only_when_both_long_runs_are_complete(study, tmp_path):
    active = _long_run(
        study, tmp_path / "a", "active", [250 * M, 500 * M],
        [(250 * M, None, None), (500 * M, 84.0, 84.5)], budget=500 * M,
    )  # fmt: skip
    passive = _long_run(
        study, tmp_path / "p", "passive", [250 * M, 500 * M],
        [(250 * M, 85.0, 85.5), (500 * M, 84.5, 85.0)], budget=500 * M,
    )  # fmt: skip
    order = study.long_order_lines([active, passive])
    assert order[0] == "The order of the cars, final (both runs complete):"
    assert order[2] == (
        "- by 100 M: active - passive best det. lap not both lapped; best median of 5 "
        "offset laps not both lapped"
    )
    # by 300, 400 and 500 M both runs stand at 500 M, the furthest both reached:
    # said once, as the 500 M milestone (two header lines and five milestones).
    assert len(order) == 2 + 5
    assert order[-1] == (
        "- by 500 M: active - passive best det. lap -0.50 s (active faster); best "
        "median of 5 offset laps -0.50 s (active faster)"
    )
    passive = _long_run(
        study, tmp_path / "p2", "passive", [250 * M, 450 * M],
        [(250 * M, 85.0, 85.5)], budget=500 * M,
    )  # fmt: skip
    order = study.long_order_lines([active, passive])  # one of two complete
    assert order[0] == "The order of the cars, provisional (runs training):"


def test_best_lap_and_best_median_follow_trainings_own_rules(study):
    """A centre-line lap counts only when finished; a median counts whenever it is
    finite, as when training keeps its best policy (`train.evaluation_step`), even
    if the centre-line lap failed; the earliest wins a tie."""
    evals = [
        dict(env_steps=1, finished=True, lap_time=90.0, lap_time_median=None),
        dict(env_steps=2, finished=False, lap_time=70.0, lap_time_median=80.0),
        dict(env_steps=3, finished=True, lap_time=86.0, lap_time_median=86.0),
        dict(env_steps=4, finished=True, lap_time=86.0, lap_time_median=float("nan")),
    ]
    assert study.best_eval_by(evals, 4)["env_steps"] == 3  # 70.0 did not finish
    assert study.best_eval_by(evals, 4, study.MEDIAN_KEY)["env_steps"] == 2
    assert math.isnan(study.best_by(evals, 1, study.MEDIAN_KEY))  # none up to step 1
    assert study.best_by(evals, 2) == 90.0
    assert study.best_eval_by(evals, None) is None


def test_the_six_percent_question_uses_complete_runs_and_counts_no_lap_as_slow(
    study,
):
    run = _campaign_run
    new = [
        # active: 3 complete seeds, median 78.0 s; 1.06 x 73.75 = 78.175 s: met, final
        run("active", 0, 78.0),
        run("active", 1, 77.0),
        run("active", 2, 90.0),
        run("active", 0, 60.0, skid=0.3),  # another tyre: not counted
        # passive: two complete, one without a lap (infinitely slow): median of
        # (80.0, inf) is inf, so missed, and provisional (seed 2 still training)
        run("passive", 0, 80.0),
        run("passive", 1, math.nan),
        run("passive", 2, 70.0, steps=50),
    ]
    lines = study.within_qss_lines(new)
    assert lines[2] == "| active | 3 of 3 | 78.00 | 1.058 | <= 78.17 | **met** |"
    assert (
        lines[3]
        == "| passive | 2 of 3 | none | - | <= 79.51 | *provisionally missed* |"
    )
    assert lines[4] == "| fixed_split | 0 of 3 | - | - | <= 78.84 | - |"
