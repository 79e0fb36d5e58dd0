"""The run directory: one owner for what a training run writes where.

A run directory holds

* ``config.json``: the run's current :class:`a4wd_jax.config.TrainConfig`;
* ``run.json``: how the run came about: the command line, the git revision, the
  package versions, the host, and a **history** of the changes made on resume (which
  field, old and new value, from which iteration), so the config never misstates
  what earlier iterations ran with;
* ``metrics.csv``, ``tb/``, ``evals/`` (the logs), ``checkpoint.msgpack`` and the
  policy exports (formats: :mod:`a4wd_jax.checkpoint`), ``evaluation/`` and
  ``analysis/`` (written by the evaluate and report CLIs).

Every file name is a constant here (`OWNED` is built from them), and so is the
bookkeeping of the best-lap policy across checkpoints and resumes.

:class:`RunDir` creates it (refusing a non-empty folder unless asked to overwrite a
previous run), reopens it for ``--resume`` (applying the fields that may change and
rejecting the rest), and trims the logs back to the checkpoint a resumed run
continues from. Only process 0 writes (several hosts).
"""

from __future__ import annotations

import csv
import dataclasses
import errno
import fcntl
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import jax

from a4wd_jax import checkpoint as ckpt
from a4wd_jax.config import TrainConfig
from a4wd_jax.files import json_text, write_atomic, write_json

CONFIG = "config.json"
RUN = "run.json"
METRICS = "metrics.csv"
EVALS = "evals"
SUMMARY = "evals/summary.jsonl"
EVAL_LAPS = "step_*.npz"  # in EVALS: the telemetry of each evaluation's first lap


def eval_lap(env_steps: int) -> str:
    """The file (relative to the run directory) of the evaluation lap at a step."""
    return f"{EVALS}/step_{env_steps:012d}.npz"


def eval_lap_step(path: Path) -> int | None:
    """The env step an evaluation lap's file name holds (None: not such a file)."""
    digits = Path(path).stem.removeprefix("step_")
    return (
        int(digits)
        if Path(path).stem.startswith("step_") and digits.isdigit()
        else None
    )


TB = "tb"
LOCK = "run.lock"  # held (flock) by the process that trains in the folder
CHECKPOINT = "checkpoint.msgpack"  # the whole training state (a4wd_jax.checkpoint)
LEGACY = ("checkpoint.npz", "checkpoint.json")  # the first trainer's checkpoint
LATEST_POLICY = "policy.msgpack"  # the policy of the latest checkpoint
BEST_POLICY = "best_policy.msgpack"  # the fastest deterministic lap's policy
BEST_AT_CHECKPOINT = "best_policy.checkpoint.msgpack"  # the best as of that checkpoint
EVALUATION = "evaluation"  # laps driven by `python -m a4wd_jax.evaluate`
ANALYSIS = "analysis"  # figures and tables of `python -m a4wd_jax.report`
# What a run writes at its top level (an --overwrite removes only these).
OWNED = frozenset(
    {
        CONFIG,
        RUN,
        LOCK,
        METRICS,
        EVALS,
        TB,
        EVALUATION,
        ANALYSIS,
        CHECKPOINT,
        *LEGACY,
        LATEST_POLICY,
        BEST_POLICY,
        BEST_AT_CHECKPOINT,
    }
)
# Fields a resumed run may change: they steer the host loop, not the computation.
RESUMABLE = (
    "total_steps",
    "eval_every",
    "checkpoint_every",
    "eval_laps",
    "eval_offset",
    "eval_sampled_laps",
)
PACKAGES = ("a4wd_jax", "jax", "jaxlib", "flax", "optax", "brax", "numpy")


class RunDirError(ValueError):
    """The folder cannot hold (or continue) this run; the message says why."""


def is_owned(name: str) -> bool:
    """A top-level name that a run writes (or a temporary file of one)."""
    return name in OWNED or (name.endswith(".tmp") and name[:-4] in OWNED)


def _sync(tag: str) -> None:
    """All processes meet here (several hosts); nothing on one process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(tag)


def git_revision() -> str | None:
    """The package checkout's commit (``+dirty`` with local changes), or None."""
    root = Path(__file__).resolve().parents[1]

    def git(*args):
        return subprocess.run(
            ["git", *args], cwd=root, capture_output=True, text=True, timeout=10
        )

    try:
        top = git("rev-parse", "--show-toplevel")
        # An installed package inside some other repository is not its checkout.
        if top.returncode or Path(top.stdout.strip()).resolve() != root:
            return None
        rev = git("rev-parse", "HEAD")
        if rev.returncode:
            return None
        dirty = git("status", "--porcelain", "--untracked-files=no")
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def versions() -> dict:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def provenance(command: list[str] | None) -> dict:
    """Where and how: time, command line, git revision, versions, host, devices."""
    return {
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": list(sys.argv if command is None else command),
        "git": git_revision(),
        "versions": versions(),
        "host": platform.node(),
        "devices": [str(d) for d in jax.devices()],
    }


def config_changes(old: TrainConfig, new: TrainConfig) -> dict:
    """{field: [old, new]} of the fields that differ."""
    a, b = dataclasses.asdict(old), dataclasses.asdict(new)
    return {k: [a[k], b[k]] for k in a if a[k] != b[k]}


def check_resumable(old: TrainConfig, new: TrainConfig) -> dict:
    """The changes from ``old`` to ``new``; RunDirError if one may not change."""
    changes = config_changes(old, new)
    fixed = sorted(set(changes) - set(RESUMABLE))
    if fixed:
        name = fixed[0]
        raise RunDirError(
            f"{name} cannot change on resume (the run was trained with "
            f"{name}={changes[name][0]!r}); only {', '.join(RESUMABLE)} can: start a "
            "new run for the other fields"
        )
    if "total_steps" in changes:
        bound = [
            name
            for name, horizon, used in (
                ("lr_horizon", old.lr_horizon, True),
                ("std_cap_horizon", old.std_cap_horizon, bool(old.std_cap_start)),
            )
            if used and not horizon
        ]
        if bound:
            raise RunDirError(
                f"total_steps cannot change on resume: {bound[0]} = 0 makes the run's "
                f"budget ({old.total_steps}) its schedule's horizon; start a new run, "
                "or one with an explicit horizon"
            )
    return changes


class RunDir:
    """A run's folder (see the module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.writer = jax.process_index() == 0
        self._lock = None

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    # ---------------------------------------------------------------- one trainer

    def lock(self) -> RunDir:
        """Hold the folder for this process: RunDirError if another holds it.

        An advisory ``flock`` on ``run.lock`` (process 0 only), released by
        :meth:`unlock` or when the process ends in any way (SIGKILL included), so a
        crash never leaves the folder locked. Two trainers in one folder (a second
        ``--resume`` while the first runs) would overwrite each other's checkpoints.
        """
        if not self.writer or self._lock is not None:
            return self
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"{self.path} is a file, not a run directory")
        self.path.mkdir(parents=True, exist_ok=True)
        fd = os.open(self / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
            os.close(fd)
            if e.errno in (errno.EAGAIN, errno.EACCES):
                raise RunDirError(
                    f"{self.path} is in use by another process (pid {holder}): wait "
                    "for it to finish, or stop it (Ctrl-C saves a checkpoint)"
                ) from None
            raise
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock = fd
        return self

    def unlock(self) -> None:
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            os.close(self._lock)
            self._lock = None

    def in_use(self) -> bool:
        """Whether another process holds the folder now (see :meth:`lock`)."""
        if not (self / LOCK).exists() or self._lock is not None:
            return False
        probe = RunDir(self.path)
        try:
            probe.lock()
        except RunDirError:
            return True
        probe.unlock()
        return False

    # ---------------------------------------------------------------- a new run

    def create(
        self,
        config: TrainConfig,
        command: list[str] | None = None,
        overwrite: bool = False,
    ) -> RunDir:
        """Start a new run here: refuse a folder in use, write config and run.json.

        Args:
          overwrite: remove an earlier run's files first (only the files a run
            writes, :data:`OWNED`; a folder with anything else is refused).
        """
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"{self.path} is a file, not a run directory")
        # Everything that could fail is done before the folder is touched.
        config_text = config.to_json()
        run_text = json_text({"created": provenance(command), "history": []})
        present = sorted(p.name for p in self.path.iterdir()) if self.exists() else []
        present = [name for name in present if name != LOCK]  # ours, if held
        if present and not overwrite:
            hint = (
                f"continue it with --resume {self.path}, or "
                if self.has_checkpoint()
                else ""
            )
            raise RunDirError(
                f"{self.path} is not empty ({', '.join(present[:5])}"
                f"{', ...' if len(present) > 5 else ''}): {hint}choose another --out "
                "or pass --overwrite"
            )
        foreign = [name for name in present if not is_owned(name)]
        if foreign:
            raise RunDirError(
                f"--overwrite {self.path}: it holds files that are not a run's "
                f"({', '.join(foreign[:5])}); remove them yourself"
            )
        _sync("a4wd_jax.rundir.create.checked")
        if self.writer:
            for name in present:
                target = self.path / name
                if target.is_dir():
                    shutil.rmtree(target)
                else:
                    target.unlink()
            (self.path / EVALS).mkdir(parents=True, exist_ok=True)
            write_atomic(self / CONFIG, config_text.encode())
            write_atomic(self / RUN, run_text.encode())
        _sync("a4wd_jax.rundir.create.written")
        return self

    def exists(self) -> bool:
        return self.path.is_dir()

    def has_checkpoint(self) -> bool:
        return has_checkpoint(self.path)

    # ---------------------------------------------------------------- resuming

    def config(self) -> TrainConfig:
        """The saved config; RunDirError if there is none or it is not valid."""
        path = self / CONFIG
        if not path.exists():
            raise RunDirError(f"{self.path} is not a run directory (no {CONFIG})")
        try:
            return TrainConfig.from_json(path.read_text())
        except (ValueError, TypeError) as e:
            raise RunDirError(f"{path}: {e}") from None

    def record_resume(
        self,
        new: TrainConfig,
        iteration: int,
        env_steps: int,
        command: list[str] | None = None,
    ) -> dict:
        """Check and record a resume at ``iteration`` with config ``new``.

        Returns:
          The changes applied ({field: [old, new]}).
        Raises:
          RunDirError: a field that cannot change on resume differs.
        """
        changes = check_resumable(self.config(), new)
        if self.writer:
            record = self.record()
            history = record.setdefault("history", [])
            last = history[-1].get("config") if history else None
            if last is not None:  # changes since the last recorded resume
                try:
                    changes = config_changes(TrainConfig(**_tuples(last)), new)
                except (TypeError, ValueError):
                    pass
            entry = provenance(command)
            entry.update(
                iteration=iteration,
                env_steps=env_steps,
                changes=changes,
                config=dataclasses.asdict(new),
            )
            history.append(entry)
            # config.json first: a crash between the two writes leaves the change
            # applied and unrecorded, and the next resume records it (against the
            # last entry's config).
            if changes or new != self.config():
                write_atomic(self / CONFIG, new.to_json().encode())
            write_json(self / RUN, record)
        return changes

    def record(self) -> dict:
        """run.json (an empty record for runs written before it existed)."""
        path = self / RUN
        if not path.exists():
            return {"created": None, "history": []}
        try:
            record = json.loads(path.read_text())
        except ValueError as e:
            raise RunDirError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(record, dict) or not isinstance(
            record.get("history", []), list
        ):
            raise RunDirError(f"{path}: not a run record (no history list)")
        return record

    def trim(self, iteration: int, env_steps: int) -> None:
        """Drop what was logged after the checkpoint (iteration, env steps).

        The metrics rows after ``iteration`` (and a row a crash cut short), the
        evaluation summaries and telemetry after ``env_steps``: the resumed run then
        reads as one uninterrupted run. (TensorBoard events: :class:`MetricsLog`
        purges them.)
        """
        if not self.writer:
            return
        for stale in self.path.glob("*.tmp"):  # a write a crash cut short
            if is_owned(stale.name):
                stale.unlink()
        self._trim_metrics(iteration)
        summary = self / SUMMARY
        if summary.exists():
            kept = []
            for line in summary.read_text().splitlines():
                try:
                    if line.strip() and json.loads(line)["env_steps"] <= env_steps:
                        kept.append(line)
                except (ValueError, KeyError):  # a line a crash cut short
                    continue
            write_atomic(summary, "".join(f"{line}\n" for line in kept).encode())
        for lap in (self / EVALS).glob(EVAL_LAPS):
            step = eval_lap_step(lap)
            if step is not None and step > env_steps:
                lap.unlink()

    def _trim_metrics(self, iteration: int) -> None:
        path = self / METRICS
        if not path.exists():
            return
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            fields = reader.fieldnames
            rows = [r for r in reader if _complete(r)]
        if not fields:
            return
        rows = [r for r in rows if int(r["iteration"]) <= iteration]
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, path)


def _tuples(config: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}


def _complete(row: dict) -> bool:
    """A CSV row that was written whole (a crash can cut the last line short)."""
    return None not in row.values() and str(row.get("iteration", "")).isdigit()


# --------------------------------------------------------------------------------
# The checkpoint and the policy exports of a run directory (formats: checkpoint)


def has_checkpoint(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds a checkpoint (either format) to resume from."""
    return any((Path(run_dir) / n).exists() for n in (CHECKPOINT, LEGACY[0]))


def save_checkpoint(run_dir: Path, ts, meta: dict) -> Path:
    """Write ``run_dir``'s checkpoint (atomically); a converted run keeps one, the new
    one. Returns its path."""
    path = ckpt.save_checkpoint(Path(run_dir) / CHECKPOINT, ts, meta)
    if jax.process_index() == 0:
        for name in LEGACY:
            (Path(run_dir) / name).unlink(missing_ok=True)
    return path


def load_checkpoint(run_dir: Path, template) -> tuple:
    """(state, metadata) of ``run_dir``'s checkpoint (`checkpoint.load_checkpoint`;
    a first-trainer run's by `checkpoint.load_legacy_checkpoint`).

    Raises:
      CheckpointError: no checkpoint (the message says how to start again), or one
        that `checkpoint.load_checkpoint` refuses.
    """
    run_dir = Path(run_dir)
    path = run_dir / CHECKPOINT
    if not path.exists() and (run_dir / LEGACY[0]).exists():
        return ckpt.load_legacy_checkpoint(
            run_dir / LEGACY[0], run_dir / LEGACY[1], template
        )
    if not path.exists():
        raise ckpt.CheckpointError(
            f"no checkpoint in {run_dir} (expected {CHECKPOINT}; a run stopped before "
            "its first checkpoint cannot be resumed: start it again with --overwrite)"
        )
    return ckpt.load_checkpoint(path, template)


def checkpoint_meta(run_dir: Path) -> dict | None:
    """The metadata of ``run_dir``'s checkpoint (either format); None if it has none."""
    run_dir = Path(run_dir)
    if (run_dir / CHECKPOINT).exists():
        return ckpt.read_checkpoint(run_dir / CHECKPOINT)[1]
    if (run_dir / LEGACY[1]).exists():
        return ckpt.read_legacy_meta(run_dir / LEGACY[1])
    return None


def keep_best_with_checkpoint(run_dir: Path) -> None:
    """Copy the best-lap policy as it stands at a checkpoint (atomically)."""
    best = Path(run_dir) / BEST_POLICY
    if best.exists() and jax.process_index() == 0:
        write_atomic(Path(run_dir) / BEST_AT_CHECKPOINT, best.read_bytes())


def check_best_files(run_dir: Path) -> None:
    """CheckpointError if a best-lap policy file of ``run_dir`` is unreadable."""
    for name in (BEST_POLICY, BEST_AT_CHECKPOINT):
        if (Path(run_dir) / name).exists():
            meta = ckpt.policy_meta(Path(run_dir) / name)
            if not isinstance(meta.get("env_steps"), int):
                raise ckpt.CheckpointError(
                    f"{Path(run_dir) / name}: no env_steps record"
                )


def best_for_resume(run_dir: Path, env_steps: int) -> float:
    """Make the best-lap policy belong to the resumed run's past; return its lap [s].

    An evaluation after the last checkpoint may have written a best-lap policy that the
    resumed run will recompute (bit for bit on the same machine and software, but not
    necessarily elsewhere): such a file is replaced by the best as of the checkpoint,
    or removed if there was none then.
    """
    run_dir = Path(run_dir)
    best = run_dir / BEST_POLICY
    if jax.process_index() != 0:
        return best_lap(run_dir)
    if best.exists() and ckpt.policy_meta(best)["env_steps"] > env_steps:
        kept = run_dir / BEST_AT_CHECKPOINT
        if kept.exists() and ckpt.policy_meta(kept)["env_steps"] <= env_steps:
            os.replace(kept, best)
        else:
            best.unlink()
    # The copy now matches the checkpoint (a crash may have kept it from being
    # refreshed when the checkpoint landed).
    keep_best_with_checkpoint(run_dir)
    return best_lap(run_dir)


def best_lap(run_dir: Path) -> float:
    """[s] the lap of ``run_dir``'s best policy (inf if there is none): its
    evaluation's median lap (``lap_time_median``), or the single lap of a run
    evaluated before evaluations drove several."""
    path = Path(run_dir) / BEST_POLICY
    if not path.exists():
        return math.inf
    meta = ckpt.policy_meta(path)
    lap = meta.get("lap_time_median", meta.get("lap_time"))
    return math.inf if lap is None else float(lap)
