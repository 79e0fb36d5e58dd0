"""Runs that never lie and never break: the run directory, resume flags, checkpoints
keyed by name, malformed inputs, crashes (real subprocesses) and reproducibility."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from a4wd_jax import checkpoint as ckpt
from a4wd_jax import config as cfg
from a4wd_jax import evaluate, rundir, train

REPO = Path(__file__).resolve().parents[1]
VOLATILE = {"wall_time", "env_steps_per_s"}  # the only columns that may differ


def tiny_args(oval: str, out: Path, total: int = 256) -> list[str]:
    return [
        "--preset",
        "tiny",
        "--track",
        oval,
        "--out",
        str(out),
        "--no-progress",
        "--total-steps",
        str(total),
        "--set",
        "finish_distance=300",
        "--set",
        "time_limit=20",
    ]


def tiny_config(oval: str, **changes) -> cfg.TrainConfig:
    return cfg.preset(
        "tiny", track=oval, finish_distance=300.0, time_limit=20.0, **changes
    )


@pytest.fixture(scope="module")
def finished_run(oval, tmp_path_factory) -> Path:
    """A 2-iteration tiny run made with the command line (in this process)."""
    run = tmp_path_factory.mktemp("finished") / "run"
    assert train.main(tiny_args(oval, run)) == 0
    return run


def rows(run: Path) -> list[dict]:
    with open(run / "metrics.csv", newline="") as f:
        return [
            {k: v for k, v in r.items() if k not in VOLATILE} for r in csv.DictReader(f)
        ]


def error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# ------------------------------------------------------------------------------------
# The run directory


def test_run_directory_records_provenance(finished_run, oval):
    record = json.loads((finished_run / rundir.RUN).read_text())
    created = record["created"]
    assert created["command"][-len(tiny_args(oval, finished_run)) :] == tiny_args(
        oval, finished_run
    )
    assert created["versions"]["jax"] == jax.__version__
    assert created["git"] is None or len(created["git"].split("+")[0]) == 40
    assert record["history"] == []
    saved = cfg.TrainConfig.from_json((finished_run / "config.json").read_text())
    assert saved == tiny_config(oval, total_steps=256)
    names = {p.name for p in finished_run.iterdir()}
    assert {"config.json", "run.json", "metrics.csv", rundir.CHECKPOINT} <= names
    assert not {n for n in names if n.endswith(".tmp")}


def test_a_relative_track_path_is_stored_absolute(oval, tmp_path, monkeypatch):
    monkeypatch.chdir(Path(oval).parent)
    args = train._parser().parse_args(["--track", Path(oval).name, "--preset", "tiny"])
    assert train.config_from_args(args).track == str(Path(oval).resolve())
    args = train._parser().parse_args(["--track", "brondehach"])
    assert train.config_from_args(args).track == "brondehach"  # a shipped name


def test_a_new_run_refuses_a_used_folder_and_overwrite_spares_foreign_files(tmp_path):
    config = cfg.preset("tiny")
    run = rundir.RunDir(tmp_path / "run").create(config, ["x"])
    (run / "metrics.csv").write_text("iteration\n1\n")
    with pytest.raises(rundir.RunDirError, match="not empty .*--overwrite"):
        rundir.RunDir(run.path).create(config)
    rundir.RunDir(run.path).create(config, overwrite=True)
    assert not (run / "metrics.csv").exists() and (run / "config.json").exists()
    # A write that a crash cut short is the run's own: overwrite removes it too.
    (run / "checkpoint.msgpack.tmp").write_bytes(b"torn")
    rundir.RunDir(run.path).create(config, overwrite=True)
    assert not (run / "checkpoint.msgpack.tmp").exists()
    (run / "my_notes.txt").write_text("keep me")
    with pytest.raises(rundir.RunDirError, match="my_notes.txt"):
        rundir.RunDir(run.path).create(config, overwrite=True)
    assert (run / "my_notes.txt").read_text() == "keep me"


def test_a_folder_in_use_is_refused(finished_run, oval, tmp_path, capsys):
    """A second trainer (a --resume while the first runs) is refused, files intact."""
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    before = sorted(
        (p.name, p.stat().st_size) for p in run.iterdir() if p.name != "run.lock"
    )
    holder = rundir.RunDir(run).lock()  # flock: a second open file is refused too
    try:
        assert train.main(["--resume", str(run), "--total-steps", "512"]) == 2
        assert f"is in use by another process (pid {os.getpid()})" in error_line(capsys)
        fresh = tmp_path / "fresh"
        rundir.RunDir(fresh).lock()
        assert train.main(tiny_args(oval, fresh)) == 2
        assert "is in use by another process" in error_line(capsys)
    finally:
        holder.unlock()
    after = sorted(
        (p.name, p.stat().st_size) for p in run.iterdir() if p.name != "run.lock"
    )
    assert after == before


def test_a_killed_holder_leaves_the_folder_usable(tmp_path):
    """The lock dies with its process (SIGKILL), and a fresh run may use the folder."""
    run = tmp_path / "run"
    code = (
        "import sys, time\n"
        "from a4wd_jax.rundir import RunDir\n"
        "RunDir(sys.argv[1]).lock()\n"
        "print('held', flush=True)\n"
        "time.sleep(120)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(run)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "held"
        assert rundir.RunDir(run).in_use()
        assert (run / "run.lock").read_text().strip() == str(proc.pid)
    finally:
        proc.kill()
        proc.wait()
    assert not rundir.RunDir(run).in_use()
    # Only the (released) lock file is there: the folder counts as empty.
    rundir.RunDir(run).create(cfg.preset("tiny"))
    assert (run / "config.json").exists()


def test_trim_drops_what_came_after_the_checkpoint(tmp_path):
    run = rundir.RunDir(tmp_path).create(cfg.preset("tiny"))
    (run / "metrics.csv").write_text("iteration,env_steps,x\n1,128,0.5\n2,256,0.6\n3,3")
    lines = [{"env_steps": 128}, {"env_steps": 256}]
    text = "".join(json.dumps(x) + "\n" for x in lines) + '{"env_st'
    (run / rundir.SUMMARY).write_text(text)
    for steps in (128, 256):
        (run / rundir.EVALS / f"step_{steps:012d}.npz").write_bytes(b"")
    run.trim(iteration=1, env_steps=128)
    assert (run / "metrics.csv").read_text().splitlines() == [
        "iteration,env_steps,x",
        "1,128,0.5",
    ]
    assert (run / rundir.SUMMARY).read_text() == '{"env_steps": 128}\n'
    assert [p.name for p in (run / rundir.EVALS).glob("*.npz")] == [
        "step_000000000128.npz"
    ]


def test_resume_applies_what_may_change_and_records_it(finished_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    assert train.main(["--resume", str(run), "--envs", "16"]) == 2
    assert "num_envs cannot change on resume" in error_line(capsys)
    for flag in (["--out", str(tmp_path)], ["--preset", "cpu"]):
        assert train.main(["--resume", str(run), *flag]) == 2
        assert f"{flag[0]} cannot be used with --resume" in error_line(capsys)
    args = ["--resume", str(run), "--no-progress", "--total-steps", "512"]
    assert train.main([*args, "--set", "eval_every=128"]) == 0
    config = cfg.TrainConfig.from_json((run / "config.json").read_text())
    assert (config.total_steps, config.eval_every) == (512, 128)
    (entry,) = json.loads((run / rundir.RUN).read_text())["history"]
    assert entry["iteration"] == 2 and entry["env_steps"] == 256
    assert entry["changes"] == {"total_steps": [256, 512], "eval_every": [512, 128]}
    # A plain resume keeps the new total (it is in config.json): nothing to do.
    assert train.main(["--resume", str(run), "--no-progress"]) == 0
    assert len(rows(run)) == 4
    assert rundir.checkpoint_meta(run)["env_steps"] == 512
    # The new eval_every was applied: evaluations after 384 and 512 steps.
    summary = (run / rundir.SUMMARY).read_text().splitlines()
    assert [json.loads(line)["env_steps"] for line in summary] == [384, 512]


def test_checkpoint_is_keyed_by_name_without_derived_outputs(finished_run):
    state, meta = ckpt.read_checkpoint(finished_run / rundir.CHECKPOINT)
    assert meta["iteration"] == 2 and meta["env_steps"] == 256
    # No evaluation yet (the tiny preset evaluates every 512 steps): NaN as null.
    assert meta["last_evaluation"]["env_steps"] is None
    assert meta["last_evaluation"]["lap_time_exploited"] is None
    assert "params/params/trunk_0/kernel" in state
    assert "env_state/info/rng" in state and "obs_stats/count" in state
    assert not [k for k in state if ckpt.is_derived(k)]
    assert not [k for k in state if "telemetry" in k or "final_obs" in k]


# ------------------------------------------------------------------------------------
# Malformed inputs: one line naming the problem, exit status 2, no traceback


def _bad_xml(tmp_path: Path) -> str:
    path = tmp_path / "broken.xml"
    path.write_text('<?xml version="1.0"?>\n<params name="track"><section name="Ma')
    return str(path)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--envs", "0"], "num_envs"),
        (["--preset", "huge"], "unknown preset 'huge'"),
        (["--track", "{tmp}/nowhere.xml"], "nowhere.xml"),
        (["--track", "{bad_xml}"], "broken.xml"),
        (["--set", "no_such_field=1"], "unknown config field(s): no_such_field"),
        (["--set", "gamma=2"], "gamma must be in (0, 1]"),
        (["--set", "gamma"], "--set expects FIELD=VALUE"),
        (["--set", "num_envs=many"], "num_envs must be an integer, got 'many'"),
        (["--set", "ent_coef=NaN"], "ent_coef must be finite, got nan"),
        (["--resume", "{tmp}"], "no config.json"),
    ],
    ids=lambda x: x if isinstance(x, str) else " ".join(x)[:30],
)
def test_bad_command_lines_are_one_line_errors(tmp_path, capsys, args, message):
    args = [
        a.format(tmp=tmp_path, bad_xml=_bad_xml(tmp_path) if "bad_xml" in a else "")
        for a in args
    ]
    out = ["--out", str(tmp_path / "run")] if "--resume" not in args else []
    assert train.main([*args, *out]) == 2
    assert message in error_line(capsys)
    assert not (tmp_path / "run").exists()  # nothing written for a refused run


@pytest.mark.parametrize("created", [False, True], ids=["before", "after create"])
def test_ctrl_c_before_the_loop_says_what_is_on_disk(
    tmp_path, capsys, monkeypatch, created
):
    """Ctrl-C in the set-up or the first compile (before the loop's own handler):
    exit status 130 and one line that says how to go on, no traceback."""

    def interrupted(config, path, **kwargs):
        if created:
            rundir.RunDir(path).create(config)
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "train", interrupted)
    out = tmp_path / "run"
    assert train.main(["--preset", "tiny", "--out", str(out), "--no-progress"]) == 130
    err = capsys.readouterr().err.strip()
    assert err.startswith("interrupted before training started")
    if created:
        assert f"{out} has no checkpoint yet: start again with --overwrite" in err
    else:
        assert err.endswith("nothing was written") and not out.exists()


@pytest.mark.parametrize(
    "args, message",
    [(["--envs", "abc"], "invalid int value: 'abc'"), (["--car", "bus"], "'bus'")],
)
def test_bad_flag_values_are_argparse_errors(capsys, args, message):
    with pytest.raises(SystemExit) as exit_info:
        train.main(args)
    assert exit_info.value.code == 2
    assert message in error_line(capsys)


def _spoil(finished_run: Path, tmp_path: Path, how: str) -> Path:
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    config = json.loads((run / "config.json").read_text())
    if how == "unknown key":
        config["warp_speed"] = 9
    elif how == "wider network":  # as if the code's network had changed
        config["trunk"] = [32, 64]
    elif how == "corrupt checkpoint":
        data = (run / rundir.CHECKPOINT).read_bytes()
        (run / rundir.CHECKPOINT).write_bytes(data[: len(data) // 3])
    elif how == "corrupt policy":
        (run / rundir.BEST_POLICY).write_bytes(b"\x93not msgpack at all")
        (run / rundir.LATEST_POLICY).write_bytes(b"")
    (run / "config.json").write_text(json.dumps(config))
    return run


@pytest.mark.parametrize(
    "how, message",
    [
        ("unknown key", "unknown config field(s): ['warp_speed']"),
        # The first key in the state's order: the policy head after the wider layer.
        ("wider network", "'params/params/policy_head/kernel' has shape [32, 5], "),
        ("corrupt checkpoint", "not a checkpoint"),
    ],
)
def test_bad_runs_are_refused_on_resume(finished_run, tmp_path, capsys, how, message):
    run = _spoil(finished_run, tmp_path, how)
    before = sorted((p.name, p.stat().st_size) for p in run.iterdir())
    assert train.main(["--resume", str(run), "--total-steps", "512"]) == 2
    assert message in error_line(capsys)
    assert sorted((p.name, p.stat().st_size) for p in run.iterdir()) == before


@pytest.mark.parametrize(
    "how, message",
    [
        ("wider network", "'params/policy_head/kernel' has shape [32, 5], expected "),
        ("corrupt policy", "not a policy export"),
    ],
)
def test_bad_runs_are_refused_by_evaluate(finished_run, tmp_path, capsys, how, message):
    run = _spoil(finished_run, tmp_path, how)
    assert evaluate.main([str(run), "--out", str(tmp_path / "eval")]) == 2
    assert message in error_line(capsys)


def test_cli_exit_status_in_a_subprocess(tmp_path):
    """The real entry point: --help works, an error is exit status 2, no traceback."""
    cmd = [sys.executable, "-m", "a4wd_jax.train"]
    assert subprocess.run([*cmd, "--help"], capture_output=True).returncode == 0
    res = subprocess.run(
        [*cmd, "--resume", str(tmp_path)], capture_output=True, text=True, cwd=REPO
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("error: ")


# ------------------------------------------------------------------------------------
# Reproducibility and crashes


def test_the_same_seed_and_config_give_identical_runs(oval, finished_run, tmp_path):
    """A second run (its own trainer) of the command-line run's config."""
    config = tiny_config(oval, total_steps=256)
    train.train(
        config, tmp_path / "again", progress=False, trainer=train.Trainer(config)
    )
    assert rows(tmp_path / "again") == rows(finished_run)
    a, _ = ckpt.read_checkpoint(finished_run / rundir.CHECKPOINT)
    b, _ = ckpt.read_checkpoint(tmp_path / "again" / rundir.CHECKPOINT)
    assert sorted(a) == sorted(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# A training process whose second checkpoint write is cut off half-way by SIGKILL.
_TORN_WRITE = """
import os, signal, sys
from a4wd_jax import checkpoint as ckpt, rundir, train
write, calls = ckpt.write_atomic, []
def torn(path, data):
    if path.name == rundir.CHECKPOINT:
        calls.append(path)
        if len(calls) == 2:
            with open(path.with_name(path.name + ".tmp"), "wb") as f:
                f.write(data[: len(data) // 2])
            os.kill(os.getpid(), signal.SIGKILL)
    write(path, data)
ckpt.write_atomic = torn
sys.exit(train.main(sys.argv[1:]))
"""


def _train_process(args, script=None):
    code = ["-c", script] if script else ["-m", "a4wd_jax.train"]
    return subprocess.Popen(
        [sys.executable, *code, *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _checkpointed_iteration(run: Path) -> int:
    meta = rundir.checkpoint_meta(run) if run.exists() else None
    return -1 if meta is None else int(meta["iteration"])


def _wait_for_checkpoint_after(proc, run: Path, iteration: int, timeout=240.0):
    t0 = time.time()
    while _checkpointed_iteration(run) <= iteration:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.time() - t0 < timeout, "no checkpoint written"
        time.sleep(0.05)


@pytest.mark.slow
def test_kills_and_interrupts_never_lose_the_run(oval, tmp_path):
    """SIGKILL at random moments, a SIGKILL in the middle of a checkpoint write and a
    SIGINT, each followed by --resume: the run ends exactly as one that was never
    interrupted (every metric row and every array of the final checkpoint)."""
    total = 128 * 200
    sets = ["--set", "checkpoint_every=3", "--set", "eval_every=1280"]
    run = tmp_path / "run"
    resume = ["--resume", str(run), "--no-progress"]
    rng = np.random.default_rng(0)

    # Start, then SIGKILL at a random moment after the first checkpoint.
    proc = _train_process([*tiny_args(oval, run, total), *sets])
    _wait_for_checkpoint_after(proc, run, -1)
    time.sleep(rng.uniform(0.0, 1.0))
    proc.kill()
    proc.communicate()
    # Resume; SIGKILL at a random moment after its next checkpoint.
    done = _checkpointed_iteration(run)
    proc = _train_process(resume)
    _wait_for_checkpoint_after(proc, run, done)
    time.sleep(rng.uniform(0.0, 0.5))
    proc.kill()
    proc.communicate()
    # Resume; the second checkpoint write is torn by a SIGKILL.
    done = _checkpointed_iteration(run)
    proc = _train_process(resume, script=_TORN_WRITE)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    assert (run / (rundir.CHECKPOINT + ".tmp")).exists()  # the torn write
    assert _checkpointed_iteration(run) > done  # the first write had landed whole
    # Resume; SIGINT after its next checkpoint saves and exits cleanly.
    done = _checkpointed_iteration(run)
    proc = _train_process(resume)
    _wait_for_checkpoint_after(proc, run, done)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    assert "interrupted: checkpoint saved" in out
    # Resume to the end.
    proc = _train_process(resume)
    out, err = proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    assert _checkpointed_iteration(run) == 200
    history = json.loads((run / rundir.RUN).read_text())["history"]
    assert len(history) == 4 and all(h["changes"] == {} for h in history)

    # The same run, never interrupted.
    ref = tmp_path / "ref"
    config = tiny_config(oval, total_steps=total, checkpoint_every=3, eval_every=1280)
    train.train(config, ref, progress=False)
    assert rows(run) == rows(ref)
    summary = "evals/summary.jsonl"
    assert (run / summary).read_text() == (ref / summary).read_text()
    a, _ = ckpt.read_checkpoint(run / rundir.CHECKPOINT)
    b, _ = ckpt.read_checkpoint(ref / rundir.CHECKPOINT)
    for key in b:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert sorted(p.name for p in (run / "evals").glob("*.npz")) == sorted(
        p.name for p in (ref / "evals").glob("*.npz")
    )
