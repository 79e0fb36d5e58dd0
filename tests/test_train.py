"""The trainer end to end: learning, resume, NaN stop, devices, command line."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from a4wd_jax import config as cfg
from a4wd_jax import ppo, rundir, train
from a4wd_jax import track as trk

REPO = Path(__file__).resolve().parents[1]


def tiny(oval, **changes) -> cfg.TrainConfig:
    return cfg.preset(
        "tiny", track=oval, finish_distance=300.0, time_limit=20.0, **changes
    )


def _rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_tiny_run_learns_to_drive(oval, tmp_path):
    config = tiny(
        oval,
        num_envs=32,
        rollout_steps=16,
        minibatch_size=128,
        total_steps=512 * 40,
        eval_every=512 * 40,
        stagger_steps=16,
    )
    train.train(config, tmp_path, progress=False)
    rows = _rows(tmp_path)
    reward = np.array([float(r["reward_mean"]) for r in rows])
    # The initial policy (zero mean, unit noise) barely moves and pays the action
    # penalty: about -0.1 per step. A policy that drives forward earns metres.
    first, last = reward[:5].mean(), reward[-5:].mean()
    assert last > first + 0.3, (first, last)
    assert (tmp_path / "config.json").exists()
    assert list((tmp_path / "evals").glob("step_*.npz"))
    assert list((tmp_path / "tb").iterdir())


# gSDE (noise resampled every 4 steps) with normalised observations. The resume and
# the stagger tests share it, and the tiny preset's shapes, so that the stagger test
# finds their training program compiled (total_steps, eval_every, checkpoint_every
# and stagger_steps are not part of that program).
_OBS_NORM_GSDE = {"normalize_obs": True, "use_sde": True, "sde_sample_freq": 4}


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"policy_dist": "tanh_gaussian", "normalize_obs": True},
        _OBS_NORM_GSDE,
    ],
    ids=["sb3", "tanh_obs_norm", "obs_norm_gsde"],
)
def test_resume_continues_bit_for_bit(oval, tmp_path, options):
    config = tiny(
        oval, total_steps=128 * 6, checkpoint_every=2, eval_every=128 * 3, **options
    )
    trainer = train.Trainer(config)
    whole, split = tmp_path / "whole", tmp_path / "split"
    a = train.train(config, whole, progress=False, trainer=trainer)
    train.train(config, split, progress=False, trainer=trainer, stop_after_iterations=3)
    # A crash after the checkpoint: a half-written row and a summary line too many.
    with open(split / "metrics.csv", "a") as f:
        f.write("4,512,0.0")
    with open(split / "evals" / "summary.jsonl", "a") as f:
        f.write('{"env_steps": 10000000, "finished": false}\n')
    b = train.train(config, split, resume=True, progress=False, trainer=trainer)
    for x, y in zip(
        jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # Evaluation summaries written after the checkpoint were dropped on resume.
    summary = "evals/summary.jsonl"
    assert (whole / summary).read_text() == (split / summary).read_text()
    skip = {"wall_time", "env_steps_per_s"}
    ra, rb = _rows(whole), _rows(split)
    assert len(ra) == len(rb) == 6
    for x, y in zip(ra, rb, strict=True):
        assert {k: v for k, v in x.items() if k not in skip} == {
            k: v for k, v in y.items() if k not in skip
        }


@pytest.mark.parametrize(
    "options",
    [{}, _OBS_NORM_GSDE],
    ids=["sb3", "obs_norm_gsde"],
)
def test_the_stagger_holds_each_env_for_its_offset_and_learns_nothing(oval, options):
    """The stagger runs through the training program: env i moves for the whole
    stagger (2 calls of 16 steps) less its own offset, and nothing else changes."""
    config = tiny(oval, stagger_steps=24, **options)  # 8 envs, 16 steps per call
    trainer = train.Trainer(config)
    assert ppo.stagger_calls(config) == 2  # 24 steps in whole calls of 16: 32 steps
    before, start = trainer._init(jax.random.PRNGKey(3))
    offsets = np.asarray(start.hold)
    assert offsets.min() >= 0 and offsets.max() <= 23 and len(set(offsets)) > 3
    assert offsets.max() >= config.rollout_steps  # a hold that spans the first call
    after = trainer.init(3)
    episode = after.env_state.info["episode_metrics"]
    # (32 steps, 1.6 s, of the tiny oval from standing: no episode ends, so the
    # episode length counts every step an env moved)
    assert not np.any(np.asarray(after.env_state.info["episode_done"]))
    np.testing.assert_array_equal(np.asarray(episode["length"]), 32 - offsets)
    for name in ("params", "opt_state", "obs_stats", "env_steps", "iteration"):
        for x, y in zip(
            jax.tree_util.tree_leaves(getattr(before, name)),
            jax.tree_util.tree_leaves(getattr(after, name)),
            strict=True,
        ):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)


def test_no_stagger_starts_from_the_reset(oval):
    config = tiny(oval, stagger_steps=0)
    trainer = train.Trainer(config)
    assert ppo.stagger_calls(config) == 0
    before, _ = trainer._init(jax.random.PRNGKey(0))
    for x, y in zip(
        jax.tree_util.tree_leaves(before),
        jax.tree_util.tree_leaves(trainer.init(0)),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_deadline_stops_after_the_call_that_reaches_it(oval, tmp_path):
    import time

    from a4wd_jax.rundir import checkpoint_meta

    config = tiny(oval, total_steps=128 * 3, checkpoint_every=100, eval_every=10**6)
    trainer = train.Trainer(config)
    # A deadline already past: the first compiled call runs, then a checkpoint.
    train.train(config, tmp_path, progress=False, trainer=trainer, deadline=0.0)
    assert len(_rows(tmp_path)) == 1
    assert checkpoint_meta(tmp_path)["iteration"] == 1
    # A deadline far ahead: the run goes to its end.
    far = time.time() + 3600.0
    train.train(config, tmp_path, resume=True, progress=False, trainer=trainer,
                deadline=far)  # fmt: skip
    assert len(_rows(tmp_path)) == 3
    assert checkpoint_meta(tmp_path)["env_steps"] == 128 * 3


def test_nan_stops_the_run_and_keeps_the_last_good_checkpoint(oval, tmp_path):
    config = tiny(oval, total_steps=128 * 6, checkpoint_every=1, eval_every=10**6)

    class Poisoned(train.Trainer):
        calls = 0

        def run(self, ts):
            ts, metrics = super().run(ts)
            Poisoned.calls += 1
            if Poisoned.calls == 3:
                ts = ts.replace(
                    params=jax.tree_util.tree_map(lambda p: p * np.nan, ts.params)
                )
            return ts, metrics

    with pytest.raises(train.TrainingError, match="iteration 3"):
        train.train(config, tmp_path, progress=False, trainer=Poisoned(config))

    assert rundir.checkpoint_meta(tmp_path)["iteration"] == 2


_DEVICE_SCRIPT = """
import sys, numpy as np, jax
from a4wd_jax import config as cfg, train
c = cfg.preset(
    "tiny", track=sys.argv[1], finish_distance=300.0, time_limit=20.0,
    normalize_obs=True,
)
t = train.Trainer(c)
ts, _ = t.run(t.init(0))
# The observation statistics are reduced over the devices: equal to one device's.
leaves = jax.tree_util.tree_leaves(jax.device_get((ts.params, ts.obs_stats)))
np.savez(sys.argv[2], *leaves)
print(len(jax.devices()))
"""


@pytest.mark.slow
def test_two_devices_match_one(oval, tmp_path):
    out = {}
    for n in (1, 2):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
        path = tmp_path / f"params{n}.npz"
        res = subprocess.run(
            [sys.executable, "-c", _DEVICE_SCRIPT, oval, str(path)],
            env=env,
            capture_output=True,
            text=True,
            cwd=REPO,
        )
        assert res.returncode == 0, res.stderr[-2000:]
        assert res.stdout.strip().splitlines()[-1] == str(n)
        with np.load(path) as z:
            out[n] = [z[k] for k in sorted(z.files, key=lambda s: int(s[4:]))]
    for a, b in zip(out[1], out[2], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


# The command line, the run directory, malformed inputs and crashes:
# tests/test_robustness.py.


def test_build_env_passes_every_env_setting_of_the_config():
    """``TrainConfig.env_options`` carries every field the config shares with
    ``EnvConfig`` (so a new one cannot be forgotten) and `build_env` applies them."""
    import dataclasses

    from a4wd_jax.env import EnvConfig

    shared = {f.name for f in dataclasses.fields(cfg.TrainConfig)} & {
        f.name for f in dataclasses.fields(EnvConfig)
    }
    config = cfg.preset(
        "cpu",
        car="passive",
        skid_factor=0.3,
        start="random",
        finish_distance=1234.0,
        time_limit=56.0,
        num_envs=4,
    )
    assert set(config.env_options) == shared | {"track"}
    env, batched = train.build_env(config)
    assert env.config.car == "passive"
    assert env.config.skid_factor == 0.3
    assert env.config.start == "random"
    assert env.config.finish_distance == 1234.0
    assert env.config.time_limit == 56.0
    assert env.track.name == trk.load(config.track).name


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_train_as_one_process_on_two_devices(oval, tmp_path):
    """A real multi-process run: two local processes joined by
    ``jax.distributed.initialize`` (CPU collectives: gloo), one device each, the envs
    split across them, against one process with two devices on the same seed. The
    collectives sum in another order, so the states agree to float32 rounding grown
    over 8 iterations (the two-device test's tolerance), not bit for bit."""
    flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    common = [
        sys.executable, "-m", "a4wd_jax.train", "--preset", "tiny", "--track", oval,
        "--no-progress", "--set", "finish_distance=300.0", "--set", "time_limit=20.0",
    ]  # fmt: skip
    port = _free_port()
    procs = [
        subprocess.Popen(
            [*common, "--out", str(tmp_path / "two"), "--distributed"]
            + ["--coordinator", f"localhost:{port}", "--num-processes", "2"]
            + ["--process-id", str(i)],
            env=dict(os.environ, XLA_FLAGS=flags),
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    logs = [p.communicate(timeout=900)[0] for p in procs]
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-3000:]
    one = subprocess.run(
        [*common, "--out", str(tmp_path / "one")],
        env=dict(
            os.environ, XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=2"
        ),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert one.returncode == 0, one.stderr[-3000:]
    from a4wd_jax import checkpoint as ckpt

    a, meta_a = ckpt.read_checkpoint(tmp_path / "two" / rundir.CHECKPOINT)
    b, meta_b = ckpt.read_checkpoint(tmp_path / "one" / rundir.CHECKPOINT)
    assert meta_a["env_steps"] == meta_b["env_steps"] == 1024
    assert a.keys() == b.keys()
    learned = [k for k in a if k.startswith(("params/", "obs_stats/", "opt_state/"))]
    assert learned
    for key in learned:
        np.testing.assert_allclose(a[key], b[key], rtol=1e-4, atol=1e-6, err_msg=key)
    # Only process 0 wrote the run directory; both processes finished it.
    assert all("done: 1024 env steps" in log for log in logs)


def test_programs_compiled_together_are_not_compiled_again(oval, tmp_path, caplog):
    """`Trainer.compile_programs` compiles init, the iteration and the evaluation
    ahead; a fresh run's calls then find them compiled: JAX logs no compilation
    of those three programs."""
    import logging

    # (The tiny preset's shapes: its programs may already be in the session's
    # persistent cache, which makes compile_programs quick but changes nothing here:
    # what is checked is that the run's calls reuse them in memory.)
    config = tiny(oval)
    trainer = train.Trainer(config)
    times = trainer.compile_programs()
    assert set(times) == {"init", "iteration", "evaluation", "wall_s"}
    names = ("jit(_init_state)", "jit(chunk)", "jit(_policy_laps)")

    def compiled_names():
        return [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]

    with jax.log_compiles(True), caplog.at_level(logging.WARNING, logger="jax"):
        ts = trainer.init(0)
        ts, _ = trainer.run(ts)
        trainer.evaluate_policy(ts.params, ts.obs_stats, env_steps=int(ts.env_steps))
    again = [
        m
        for m in compiled_names()
        if any(m.startswith(f"Compiling {n}") for n in names)
    ]
    assert again == [], again
    # A compile log does name these programs (the check above can see them): a
    # new trainer's first call compiles its iteration.
    caplog.clear()
    other = train.Trainer(config)
    with jax.log_compiles(True), caplog.at_level(logging.WARNING, logger="jax"):
        other.run(other.init(0))
    assert any(m.startswith("Compiling jit(chunk)") for m in compiled_names())
