"""Policy exports: names, shapes, kinds, corrupt files; and the best-lap policy."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a4wd_jax import checkpoint as ckpt
from a4wd_jax import config as cfg
from a4wd_jax import evaluate, lap_results, rundir, train
from a4wd_jax import normalization as norm
from a4wd_jax.networks import ActorCritic

BETA = cfg.preset("tiny", policy_dist="beta")


def _policy(dist="beta", trunk=(8,)):
    model = ActorCritic(action_size=2, trunk=trunk, value_layers=(4,), policy_dist=dist)
    params = model.init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))
    stats = norm.update(norm.init(3), jnp.arange(12.0).reshape(4, 3))
    return params, stats


def test_export_round_trips_names_values_and_statistics(tmp_path):
    params, stats = _policy()
    path = ckpt.export_policy(
        tmp_path / "p.msgpack", params, stats, BETA, {"lap_time": math.nan, "n": 3}
    )
    assert [p.name for p in tmp_path.iterdir()] == ["p.msgpack"]  # no temporary left
    template = jax.tree_util.tree_map(jnp.zeros_like, params)
    p2, s2, meta = ckpt.load_policy(path, template, norm.init(3), BETA)
    for a, b in zip(
        jax.tree_util.tree_leaves((params, stats)),
        jax.tree_util.tree_leaves((p2, s2)),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert meta == {"lap_time": None, "n": 3}  # NaN is stored as null


def test_mismatches_are_one_line_errors_naming_the_key(tmp_path):
    params, stats = _policy()
    path = ckpt.export_policy(tmp_path / "p.msgpack", params, stats, BETA, {})
    wider, _ = _policy(trunk=(16,))
    # Keys are compared in the tree's (name) order: policy_head's kernel differs first.
    with pytest.raises(ckpt.CheckpointError, match="'params/policy_head/kernel' has"):
        ckpt.load_policy(path, wider, norm.init(3), BETA)
    deeper, _ = _policy(trunk=(8, 8))
    with pytest.raises(ckpt.CheckpointError, match="missing 'params/trunk_1/bias'"):
        ckpt.load_policy(path, deeper, norm.init(3), BETA)
    for field, value in (
        ("policy_dist", "tanh_gaussian"),
        ("normalize_obs", True),
        ("car", "passive"),
    ):
        other = dataclasses.replace(BETA, **{field: value})
        with pytest.raises(ckpt.CheckpointError, match=f"a policy with {field}="):
            ckpt.load_policy(path, params, norm.init(3), other)
    with pytest.raises(ckpt.CheckpointError, match="'params/trunk_0/bias' is float16"):
        half = jax.tree_util.tree_map(lambda x: x, params)
        half["params"]["trunk_0"]["bias"] = half["params"]["trunk_0"]["bias"].astype(
            jnp.float16
        )
        hpath = ckpt.export_policy(tmp_path / "h.msgpack", half, stats, BETA, {})
        ckpt.load_policy(hpath, params, norm.init(3), BETA)
    gauss, _ = _policy(dist="tanh_gaussian")
    gpath = ckpt.export_policy(tmp_path / "g.msgpack", gauss, stats, BETA, {})
    # The Beta head has 2A outputs where the Gaussian's has A (and a log_std).
    with pytest.raises(ckpt.CheckpointError, match="'params/policy_head/bias' has sh"):
        ckpt.load_policy(gpath, params, norm.init(3), BETA)
    # Stored keys that the template lacks come after the template's own keys.
    with pytest.raises(ckpt.CheckpointError, match="unexpected 'log_std'"):
        ckpt._match({"log_std": np.zeros(2), "w": np.ones(2)}, {"w": np.ones(2)}, "f")
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(ckpt.CheckpointError, match="not a policy export"):
        ckpt.load_policy(bad, params, norm.init(3), BETA)
    with pytest.raises(ckpt.CheckpointError, match="no policy file"):
        ckpt.load_policy(tmp_path / "none.msgpack", params, norm.init(3), BETA)


def test_best_lap_policy_follows_the_fastest_median_lap(tmp_path, monkeypatch):
    """The best policy is the evaluation's with the fastest median of its offset
    laps (an unfinished lap infinitely slow), not the fastest single lap."""
    config = cfg.preset("tiny", eval_laps=3, eval_sampled_laps=0)
    trainer = train.Trainer(config)
    (tmp_path / "evals").mkdir()
    model_params = trainer.model.init(
        jax.random.PRNGKey(0), jnp.zeros((1, trainer.env.observation_size))
    )
    # Per evaluation, the laps from offsets 0, -1 mm, +1 mm: medians 95.0, inf
    # (one lap of three), 97.0 (the unperturbed lap is the fastest single lap
    # yet) and 93.5.
    evaluations = iter(
        [(95.0, 95.2, 94.8), (None, None, 90.0), (92.0, 97.0, 98.0), (93.5, 93.6, 93.4)]
    )

    def fake_evaluate_policy(params, obs_stats, env_steps=0, seed=0):
        laps = [
            {
                "finished": t is not None,
                "lap_time": math.nan if t is None else t,
                "distance": 3900.0 if t else 1000.0,
                "steps": 10,
                "reason": "term_finish" if t else "term_off_track",
            }
            for t in next(evaluations)
        ]
        summary = lap_results.evaluation_summary(
            laps,
            3,
            trainer.eval_offsets(),
            np.zeros((2, 5)),
            np.zeros((0, 5)),
            trainer.env.action_names,
        )
        return {"telemetry": {"time": np.zeros(2)}, "summary": summary}

    monkeypatch.setattr(trainer, "evaluate_policy", fake_evaluate_policy)
    best = {"lap_time": math.inf}
    seen = []
    for i in range(4):
        scale = float(i + 1)
        ts = SimpleNamespace(
            params=jax.tree_util.tree_map(lambda p, s=scale: p * s, model_params),
            obs_stats=norm.init(trainer.env.observation_size),
            env_steps=jnp.asarray(1000 * (i + 1)),
            iteration=jnp.asarray(i + 1),
        )
        row = train.evaluation_step(trainer, ts, tmp_path, best)
        seen.append(rundir.best_lap(tmp_path))
        assert set(row) == set(train.no_evaluation(trainer.env.action_names))
    assert seen == [95.0, 95.0, 95.0, 93.5]
    meta = ckpt.policy_meta(tmp_path / rundir.BEST_POLICY)
    assert meta["env_steps"] == 4000 and meta["lap_time_median"] == 93.5
    lines = (tmp_path / "evals" / "summary.jsonl").read_text().splitlines()
    assert len(lines) == 4 and json.loads(lines[1])["lap_time"] is None
    assert json.loads(lines[1])["lap_time_median"] is None  # JSON has no inf
    assert json.loads(lines[2])["lap_time"] == 92.0
    # evaluate's default reads that policy (the 4th parameters: 4 x the initial).
    path, label = evaluate.resolve_checkpoint(tmp_path, "best")
    assert (path.name, label) == (rundir.BEST_POLICY, "best")
    _, stats_t = trainer.templates()
    params_t, _ = trainer.templates()
    p, _, _ = ckpt.load_policy(path, params_t, stats_t, config)
    np.testing.assert_allclose(
        p["params"]["trunk_0"]["kernel"],
        4.0 * np.asarray(model_params["params"]["trunk_0"]["kernel"]),
    )


def test_best_falls_back_to_latest_and_says_so(tmp_path):
    (tmp_path / rundir.LATEST_POLICY).write_bytes(b"")
    path, label = evaluate.resolve_checkpoint(tmp_path, "best")
    assert path == Path(tmp_path) / rundir.LATEST_POLICY
    assert label.startswith("latest (no finished evaluation lap")
    with pytest.raises(FileNotFoundError, match="--checkpoint takes 'best'"):
        evaluate.resolve_checkpoint(tmp_path / "elsewhere", "latest")


def test_resume_drops_a_best_lap_found_after_the_checkpoint(tmp_path):
    params, stats = _policy()

    def best_at(steps, lap):
        meta = {"env_steps": steps, "lap_time": lap}
        ckpt.export_policy(tmp_path / rundir.BEST_POLICY, params, stats, BETA, meta)

    best_at(1000, 95.0)
    rundir.keep_best_with_checkpoint(tmp_path)  # checkpoint at 1500 steps
    best_at(1800, 91.0)  # an evaluation after it, then a crash
    # Resumed from 1500: the 91 s lap belongs to iterations that are redone.
    assert rundir.best_for_resume(tmp_path, 1500) == 95.0
    assert ckpt.policy_meta(tmp_path / rundir.BEST_POLICY)["env_steps"] == 1000
    # Without a best at the checkpoint, the later one is removed.
    (tmp_path / rundir.BEST_AT_CHECKPOINT).unlink()
    best_at(1800, 91.0)
    assert rundir.best_for_resume(tmp_path, 1500) == math.inf
    assert not (tmp_path / rundir.BEST_POLICY).exists()
    # A best from before the checkpoint stays.
    best_at(1200, 93.0)
    assert rundir.best_for_resume(tmp_path, 1500) == 93.0


def test_a_crash_before_the_best_copy_does_not_lose_the_best(tmp_path):
    """A best found before a checkpoint whose copy a crash prevented survives a
    second crash (the copy is refreshed on resume)."""
    params, stats = _policy()

    def best_at(steps, lap):
        meta = {"env_steps": steps, "lap_time": lap}
        ckpt.export_policy(tmp_path / rundir.BEST_POLICY, params, stats, BETA, meta)

    best_at(1000, 95.0)
    rundir.keep_best_with_checkpoint(tmp_path)  # checkpoint at 1000 steps
    best_at(1400, 93.0)  # then the checkpoint at 1500 lands, a crash before the copy
    assert rundir.best_for_resume(tmp_path, 1500) == 93.0  # resumed from 1500
    best_at(1800, 91.0)  # a new best after it, then a second crash
    assert rundir.best_for_resume(tmp_path, 1500) == 93.0
    assert ckpt.policy_meta(tmp_path / rundir.BEST_POLICY)["env_steps"] == 1400


def test_evaluation_lap_names_round_trip_and_foreign_files_are_not_laps():
    assert rundir.eval_lap(1_234_567) == "evals/step_000001234567.npz"
    assert rundir.eval_lap_step(Path(rundir.eval_lap(1_234_567))) == 1_234_567
    assert Path(rundir.eval_lap(0)).match(rundir.EVAL_LAPS)
    for name in ("step_.npz", "step_12a.npz", "lap_0.npz", "summary.jsonl"):
        assert rundir.eval_lap_step(Path(name)) is None
