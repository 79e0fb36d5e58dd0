"""Train the racing agent: ``python -m a4wd_jax.train --envs 2048``.

The host loop around the compiled PPO iterations of :mod:`a4wd_jax.ppo`: it logs,
evaluates and checkpoints between compiled calls. The run directory
(:mod:`a4wd_jax.rundir`, its owner) holds

* ``config.json`` (the :class:`a4wd_jax.config.TrainConfig`) and ``run.json`` (command
  line, git revision, versions, and the history of resumes and their changes);
* ``metrics.csv``: one row per iteration (losses, rewards, explored and exploited lap
  times, env steps/s); ``tb/``: TensorBoard event files of the same scalars;
* ``checkpoint.msgpack``: the whole training state keyed by name, one atomic file
  (:mod:`a4wd_jax.checkpoint`), so a crash leaves the last complete checkpoint;
  ``policy.msgpack`` / ``best_policy.msgpack``: the latest and the best-lap policy;
* ``evals/``: the telemetry of every deterministic evaluation lap (``.npz``, with the
  car kind's name, :func:`a4wd_jax.analysis.save_telemetry`).

Ctrl-C or SIGTERM saves a checkpoint and exits; ``--resume DIR`` continues bit for bit
where the run stopped (after a SIGKILL too, from the last checkpoint). A NaN in a loss,
the parameters or the observation statistics stops the run, names the iteration and
keeps the last good checkpoint.

Multi-device: the envs are sharded over ``jax.devices()`` along a 1-D mesh; the
parameters are replicated and XLA averages the gradients (the global minibatch is the
same as on one device). ``--distributed`` calls ``jax.distributed.initialize()`` first
for several hosts.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import signal
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from a4wd_jax import analysis, ppo, rundir, xla_cache
from a4wd_jax import checkpoint as ckpt
from a4wd_jax import normalization as obs_norm
from a4wd_jax import track as trk
from a4wd_jax.cars import KINDS as CAR_KINDS
from a4wd_jax.config import PRESETS, TrainConfig, preset
from a4wd_jax.files import json_text
from a4wd_jax.policy_eval import PolicyEvaluator, build_env, build_model


class TrainingError(RuntimeError):
    """Training cannot go on (a non-finite loss, parameters or statistics)."""


# ------------------------------------------------------------------------------------
# Construction


def _mesh(devices=None):
    return Mesh(np.asarray(jax.devices() if devices is None else devices), ("envs",))


def make_shard(mesh: Mesh):
    """Constrain every batch-leading array to be split over the mesh's devices."""
    n = mesh.devices.size
    if n == 1:
        return lambda tree: tree
    spec = NamedSharding(mesh, P("envs"))

    def constrain(x):
        if hasattr(x, "ndim") and x.ndim >= 1 and x.shape[0] % n == 0:
            return jax.lax.with_sharding_constraint(x, spec)
        return x

    return lambda tree: jax.tree_util.tree_map(constrain, tree)


class Trainer(PolicyEvaluator):
    """Compiled pieces of one configuration: init, iterations, and the evaluation
    programs of `a4wd_jax.policy_eval.PolicyEvaluator`."""

    def __init__(self, config: TrainConfig, devices=None):
        """Args: devices: the devices to shard the envs over (default: all)."""
        self.mesh = _mesh(devices)
        self.config = config.validate(self.mesh.devices.size)
        self.env, self.batched_env = build_env(config)
        self.model = build_model(config, self.env.action_size)
        self.optimizer = ppo.make_optimizer(config)
        self.shard = make_shard(self.mesh)
        iteration = ppo.make_iteration(
            self.batched_env, self.model.apply, self.optimizer, config, self.shard
        )

        def chunk(ts, warmup):
            def body(carry, _):
                ts, warmup, metrics = iteration(*carry)
                return (ts, warmup), metrics

            (ts, warmup), metrics = jax.lax.scan(
                body, (ts, warmup), None, length=config.iterations_per_call
            )
            return ts, warmup, metrics

        # One program for training and for the stagger (a `ppo.Warmup` argument).
        self._chunk = jax.jit(chunk, donate_argnums=0)
        self._init = jax.jit(self._init_state)
        # (made by a program, like the stagger's start, so both are placed alike)
        self._training = jax.jit(lambda: self.shard(ppo.training(config.num_envs)))()
        PolicyEvaluator.__init__(self, self.config, self.env, self.model)

    def _init_state(self, key):
        """The training state before the stagger, and the stagger's start."""
        config = self.config
        k_param, k_env, k_stagger, k_train = jax.random.split(key, 4)
        obs = jnp.zeros((1, self.env.observation_size))
        params = self.model.init(k_param, obs)
        obs_stats = obs_norm.init(self.env.observation_size)
        env_state = self.shard(self.batched_env.reset(k_env))
        warmup = self.shard(ppo.stagger_start(k_stagger, config.num_envs, config))
        return ppo.TrainState(
            params=params,
            opt_state=self.optimizer.init(params),
            env_state=env_state,
            obs_stats=obs_stats,
            key=k_train,
            env_steps=jnp.asarray(0, jnp.int32),
            iteration=jnp.asarray(0, jnp.int32),
        ), warmup

    def init(self, seed: int) -> ppo.TrainState:
        """The initial training state of ``seed``, its envs staggered (SPEC §5).

        The stagger runs the initial policy through the training program itself
        (`ppo.Warmup`: learning off, env i held for its own random offset o_i ~
        U{0, ..., stagger_steps - 1}) for `ppo.stagger_calls` calls, so the envs
        start training spread over that many moments of their episodes and no
        other program steps the env.
        """
        ts, warmup = self._init(jax.random.PRNGKey(seed))
        for _ in range(ppo.stagger_calls(self.config)):
            ts, warmup, _ = self._chunk(ts, warmup)
        return ts

    def state_template(self):
        """The training state's shapes, dtypes and shardings, without computing it.

        ``jax.eval_shape`` of the initial state before the stagger (nothing is
        compiled or run; the stagger keeps every shape): what a checkpoint is
        restored onto. Leaves with a leading env axis are split over
        the mesh, the rest replicated.
        """
        shapes = jax.eval_shape(self._init, jax.random.PRNGKey(0))[0]
        n = self.mesh.devices.size
        split = NamedSharding(self.mesh, P("envs"))
        whole = NamedSharding(self.mesh, P())
        num_envs = self.config.num_envs

        def spec(path, x):
            in_env = path and getattr(path[0], "name", None) == "env_state"
            env_axis = in_env and x.ndim >= 1 and x.shape[0] == num_envs
            sharding = split if (n > 1 and env_axis) else whole
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

        return jax.tree_util.tree_map_with_path(spec, shapes)

    def compile_programs(self, state=None) -> dict:
        """Compile the run's programs together before the first call of any.

        Each program (the initial state, where ``state`` is None; the training
        iteration; the evaluation's laps) is traced and lowered here in turn and
        compiled in a thread of its own as soon as it is lowered: XLA's compiler
        releases Python's lock, so on two cores two programs compile at once and
        the next one is traced meanwhile. JAX keeps each compiled program for the
        calls that follow with the same shapes and shardings, so none compiles
        again: a fresh run's are those of `init`'s output (``jax.eval_shape``),
        a resumed run passes its restored ``state``. The programs are those of the
        calls, compiled as they would be: nothing computed changes.

        Returns:
          {program: {"trace_lower_s", "compile_s"}, "wall_s": from the first
          trace to the last compile's end}.
        """
        key = jax.random.PRNGKey(0)
        programs = []
        if state is None:
            state = jax.eval_shape(self._init, key)[0]  # `lower` reuses the trace
            programs.append(("init", self._init, (key,)))
        cap = ppo.std_cap(jnp.asarray(0, jnp.float32), self.config)
        evaluation = (state.params, state.obs_stats, cap, key)
        programs += [
            ("iteration", self._chunk, (state, self._training)),
            ("evaluation", self._eval_policy, evaluation),
        ]
        times: dict = {}

        def compile_one(name, lowered):
            t0 = time.perf_counter()
            lowered.compile()
            times[name]["compile_s"] = time.perf_counter() - t0

        start = time.perf_counter()
        with ThreadPoolExecutor(len(programs)) as pool:
            futures = []
            for name, fn, args in programs:
                t0 = time.perf_counter()
                lowered = fn.lower(*args)
                times[name] = {"trace_lower_s": time.perf_counter() - t0}
                futures.append(pool.submit(compile_one, name, lowered))
            for f in futures:
                f.result()
        times["wall_s"] = time.perf_counter() - start
        return times

    def run(self, ts: ppo.TrainState):
        """``iterations_per_call`` iterations in one compiled call.

        Returns (state, metrics: dict of [iterations_per_call] arrays).
        """
        ts, _, metrics = self._chunk(ts, self._training)
        return ts, metrics


EVALUATION_KEYS = (
    "lap_time_exploited",
    "eval_distance",
    "lap_time_median",
    "finish_rate",
    "lap_spread",
    "lap_time_sampled",
    "sampled_gap",
)  # the evaluation columns of a metrics row (with eval_std_*, eval_saturated_*)


def no_evaluation(names=()) -> dict:
    """The evaluation columns of a metrics row before the first evaluation
    (``names``: the action's components, for the per-component columns)."""
    per = [f"eval_{what}_{n}" for what in ("std", "saturated") for n in names]
    keys = (*EVALUATION_KEYS, *per, *analysis.WHEEL_USAGE_KEYS)
    return dict.fromkeys(keys, float("nan"))


# ------------------------------------------------------------------------------------
# Logging


class MetricsLog:
    """metrics.csv (appended on resume) and TensorBoard scalars.

    On resume (``keep_steps``: the checkpoint's env steps) TensorBoard events written
    after the checkpoint are purged (the CSV and evaluation logs are trimmed by
    :meth:`a4wd_jax.rundir.RunDir.trim`). Only process 0 writes (several hosts).
    """

    def __init__(self, run_dir: Path, keep_steps: int | None = None):
        self.path = run_dir / rundir.METRICS
        self.fields: list[str] | None = None
        self.enabled = jax.process_index() == 0
        self.tb = None
        if not self.enabled:
            return
        if keep_steps is not None and self.path.exists():
            with open(self.path, newline="") as f:
                self.fields = csv.DictReader(f).fieldnames
        try:
            from tensorboardX import SummaryWriter

            purge = None if keep_steps is None else keep_steps + 1
            self.tb = SummaryWriter(str(run_dir / rundir.TB), purge_step=purge)
        except ImportError:  # pragma: no cover - tensorboardX is a dependency
            pass

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        if self.fields is None:
            self.fields = list(row.keys())
            with open(self.path, "w", newline="") as f:
                csv.DictWriter(f, fieldnames=self.fields).writeheader()
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(
                row
            )
        if self.tb is not None:
            step = int(row["env_steps"])
            for key, value in row.items():
                if key in ("iteration", "env_steps"):
                    continue
                if isinstance(value, float | int) and math.isfinite(value):
                    self.tb.add_scalar(key, value, step)
            self.tb.flush()

    def close(self):
        if self.tb is not None:
            self.tb.close()


def _finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))


def _row(it_metrics: dict, i: int, iteration: int, env_steps: int, names) -> dict:
    """One metrics row of iteration ``i`` of a compiled call.

    Per-component arrays (``policy_std``, ``saturated``) become one column per action
    component, ``policy_std_<name>`` (the distribution's spread, see
    :func:`a4wd_jax.distributions.action_std`) and ``saturated_<name>`` (share of
    sampled env actions with ``|a| > 0.99``).
    """
    m = {}
    for k, v in it_metrics.items():
        v = np.asarray(v)[i]
        if v.ndim:
            m.update({f"{k}_{n}": float(x) for n, x in zip(names, v, strict=True)})
        else:
            m[k] = float(v)
    n_laps = m.pop("laps")
    lap_sum = m.pop("lap_time_sum")
    episodes = m.pop("episodes")
    ret = m.pop("episode_return")
    best = m.pop("lap_time_min")
    return {
        "iteration": iteration,
        "env_steps": env_steps,
        "episodes": episodes,
        "episode_return_mean": ret / episodes if episodes else float("nan"),
        "laps_explored": n_laps,
        "lap_time_explored": lap_sum / n_laps if n_laps else float("nan"),
        "lap_time_explored_best": best if n_laps else float("nan"),
        **m,
    }


# ------------------------------------------------------------------------------------
# The run


def evaluation_step(trainer: Trainer, ts, run_dir: Path, best: dict) -> dict:
    """One evaluation during training (:meth:`Trainer.evaluate_policy`): telemetry,
    summary, best policy.

    Writes the unperturbed lap's telemetry to ``evals/step_<env steps>.npz`` and a
    line of ``evals/summary.jsonl``, and exports the policy to
    ``best_policy.msgpack`` when the median of the deterministic laps
    (``lap_time_median``; finite when most finished) beats ``best["lap_time"]``
    (updated). Every process drives the laps (the parameters are global arrays);
    only process 0 writes.

    Returns:
      The evaluation columns of the metrics rows (:func:`no_evaluation`'s keys).
    """
    steps = int(ts.env_steps)
    lap = trainer.evaluate_policy(ts.params, ts.obs_stats, env_steps=steps)
    s = lap["summary"]
    record = {"env_steps": steps, "iteration": int(ts.iteration), **s}
    if math.isfinite(s["lap_time_median"]) and s["lap_time_median"] < best["lap_time"]:
        best["lap_time"] = s["lap_time_median"]
        ckpt.export_policy(
            run_dir / rundir.BEST_POLICY,
            ts.params,
            ts.obs_stats,
            trainer.config,
            record,
        )
    if jax.process_index() == 0:
        analysis.save_telemetry(
            run_dir / rundir.eval_lap(steps),
            lap["telemetry"],
            trainer.config.car,
        )
        with open(run_dir / rundir.SUMMARY, "a") as f:
            line = json_text(record, indent=None).rstrip()
            f.write(line + "\n")
    out = no_evaluation(trainer.env.action_names)
    out.update({k: s[k] for k in out if k in s})
    out["lap_time_exploited"] = s["lap_time"]
    out["eval_distance"] = s["distance"]
    # No median lap reads NaN, as a checkpoint's record restores it (JSON has no inf).
    return {k: v if math.isfinite(v) else math.nan for k, v in out.items()}


def restore(trainer: Trainer, run: rundir.RunDir, command=None):
    """The state to resume from ``run``'s checkpoint, and its last evaluation.

    Everything is read and checked before anything is written: the checkpoint (onto
    a template from ``eval_shape``: nothing is compiled or run), the config changes
    (only :data:`a4wd_jax.rundir.RESUMABLE` fields may change) and the best-lap
    files. Then the resume is recorded in ``run.json``, the logs are trimmed back to
    the checkpoint, ``policy.msgpack`` is rewritten from it (a crash between the
    checkpoint and its export leaves an older export) and the best-lap policy is
    made to belong to the checkpoint's past (:func:`a4wd_jax.rundir.best_for_resume`).

    Returns:
      (state, the evaluation columns of the latest evaluation before the
      checkpoint, the env steps of that evaluation or None, the best lap [s]).
    """
    config = trainer.config
    ts, meta = rundir.load_checkpoint(run.path, trainer.state_template())
    iteration, steps = int(ts.iteration), int(ts.env_steps)
    if meta.get("iteration") != iteration or meta.get("env_steps") != steps:
        raise ckpt.CheckpointError(
            f"{run.path}: the checkpoint's record (iteration {meta.get('iteration')}) "
            f"does not belong to its state (iteration {iteration})"
        )
    rundir.check_resumable(run.config(), config)
    rundir.check_best_files(run.path)
    run.record_resume(config, iteration, steps, command)
    run.trim(iteration, steps)
    exploited = no_evaluation(trainer.env.action_names)
    saved = meta.get("last_evaluation", meta.get("exploited", {}))
    saved = dict(saved) if isinstance(saved, dict) else {}
    eval_steps = saved.pop("env_steps", None)
    exploited.update(
        {k: math.nan if v is None else v for k, v in saved.items() if k in exploited}
    )
    ckpt.export_policy(
        run / rundir.LATEST_POLICY, ts.params, ts.obs_stats, config, meta
    )
    return ts, exploited, eval_steps, rundir.best_for_resume(run.path, steps)


def train(
    config: TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    stop_after_iterations: int | None = None,
    trainer: Trainer | None = None,
    command: list[str] | None = None,
    overwrite: bool = False,
    deadline: float | None = None,
) -> ppo.TrainState:
    """Train until ``config.total_steps`` env steps; returns the final state.

    Args:
      config: the run's configuration (on resume: the saved one, with at most the
        fields of :data:`a4wd_jax.rundir.RESUMABLE` changed).
      run_dir: the run directory (created if needed; a new run needs it empty).
      resume: continue from ``run_dir``'s checkpoint.
      progress: show a progress bar.
      stop_after_iterations: stop (with a checkpoint) after this many compiled calls,
        as if interrupted; for tests.
      trainer: a :class:`Trainer` of the same configuration to reuse (saves the
        compilation).
      command: the command line to record (default ``sys.argv``).
      overwrite: a new run may replace an earlier run's files in ``run_dir``.
      deadline: a ``time.time()`` value: stop (with a checkpoint, as if interrupted)
        after the first compiled call that ends at or after it (chunks of a fixed
        wall time, as ``experiments/study.py --minutes``).

    Raises:
      RunDirError: the folder is in use (new run) or a fixed field changed (resume).
      CheckpointError: no usable checkpoint on resume. TrainingError: a non-finite
        loss or parameters.
    """
    if trainer is None or trainer.config != config:
        trainer = Trainer(config)  # a bad track fails here, before the folder exists
    run = rundir.RunDir(run_dir).lock()
    try:
        stop = Stop(stop_after_iterations, deadline)
        return _train(config, run, resume, progress, stop, trainer, command, overwrite)
    finally:
        run.unlock()


@dataclasses.dataclass(frozen=True)
class Stop:
    """When a training call stops early: after ``calls`` compiled calls, or after the
    call that ends at or after the ``deadline`` (``time.time()``); None: never."""

    calls: int | None = None
    deadline: float | None = None

    def now(self, calls: int) -> bool:
        return (self.calls is not None and calls >= self.calls) or (
            self.deadline is not None and time.time() >= self.deadline
        )


def _compile_together(trainer: Trainer, state) -> None:
    """`Trainer.compile_programs` on one device (where the calls' shardings are
    known ahead), with one line of compile times; elsewhere each program
    compiles on its first call."""
    if trainer.mesh.devices.size > 1 or jax.process_count() > 1:
        return
    t = trainer.compile_programs(state)
    parts = ", ".join(
        f"{k} {v['trace_lower_s'] + v['compile_s']:.1f} s"
        for k, v in t.items()
        if isinstance(v, dict)
    )
    print(f"compiled: {parts} (traced, lowered and compiled; {t['wall_s']:.1f} s wall)")


def _train(config, run, resume, progress, stop, trainer, command, overwrite):
    """:func:`train` in a run directory that this process holds."""
    eval_steps = None
    if resume:
        if overwrite:
            raise rundir.RunDirError("--overwrite cannot be used with --resume")
        ts, exploited, eval_steps, best_time = restore(trainer, run, command)
        _compile_together(trainer, ts)
        log = MetricsLog(run.path, keep_steps=int(ts.env_steps))
        last_good = run / rundir.CHECKPOINT
        best = {"lap_time": best_time}
    else:
        run.create(config, command, overwrite)
        _compile_together(trainer, None)
        ts = trainer.init(config.seed)
        exploited = no_evaluation(trainer.env.action_names)
        log = MetricsLog(run.path)
        last_good = None
        best = {"lap_time": math.inf}
    run_dir = run.path

    def checkpoint(state):
        meta = {
            "iteration": int(state.iteration),
            "env_steps": int(state.env_steps),
            "last_evaluation": {"env_steps": eval_steps, **exploited},
        }
        path = rundir.save_checkpoint(run_dir, state, meta)
        ckpt.export_policy(
            run_dir / rundir.LATEST_POLICY, state.params, state.obs_stats, config, meta
        )
        rundir.keep_best_with_checkpoint(run_dir)
        return path

    interrupted = {"flag": False}

    def on_signal(signum, frame):
        interrupted["flag"] = True

    old_handlers = {
        sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    bar = None
    if progress and jax.process_index() == 0:
        from tqdm import tqdm

        bar = tqdm(
            total=config.total_steps,
            initial=int(ts.env_steps),
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
            file=sys.stdout,
        )
    calls = 0
    try:
        while int(ts.env_steps) < config.total_steps:
            steps_before = int(ts.env_steps)
            t0 = time.perf_counter()
            ts, metrics = trainer.run(ts)
            jax.block_until_ready(ts)
            dt = time.perf_counter() - t0
            if not (_finite(metrics["loss"]) and _finite((ts.params, ts.obs_stats))):
                where = f"iteration {int(ts.iteration)} (env step {int(ts.env_steps)})"
                raise TrainingError(
                    f"non-finite loss or parameters at {where}; the last good "
                    f"checkpoint is {last_good or 'not written yet'}"
                )
            n_iter = config.iterations_per_call
            rate = n_iter * config.batch_size / dt
            eval_due = steps_before // config.eval_every != int(ts.env_steps) // (
                config.eval_every
            )
            if eval_due:
                exploited = evaluation_step(trainer, ts, run_dir, best)
                eval_steps = int(ts.env_steps)
            first_iteration = int(ts.iteration) - n_iter
            for i in range(n_iter):
                row = _row(
                    metrics,
                    i,
                    first_iteration + i + 1,
                    steps_before + (i + 1) * config.batch_size,
                    trainer.env.action_names,
                )
                row.update(env_steps_per_s=rate, wall_time=time.time(), **exploited)
                log.write(row)
            calls += 1
            every = config.checkpoint_every
            if (int(ts.iteration) - n_iter) // every != int(ts.iteration) // every:
                last_good = checkpoint(ts)
            if bar is not None:
                bar.update(int(ts.env_steps) - steps_before)
                bar.set_postfix(
                    sps=f"{rate:,.0f}",
                    ret=f"{row['episode_return_mean']:.0f}",
                    lap_expl=f"{row['lap_time_explored_best']:.1f}",
                    lap_expt=f"{exploited['lap_time_exploited']:.1f}",
                    refresh=False,
                )
            if interrupted["flag"] or stop.now(calls):
                break
        last_good = checkpoint(ts)
        if interrupted["flag"]:
            print(
                f"\ninterrupted: checkpoint saved to {last_good}; resume with "
                f"--resume {run_dir}"
            )
    finally:
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)
        if bar is not None:
            bar.close()
        log.close()
    return ts


# ------------------------------------------------------------------------------------
# Command line


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m a4wd_jax.train",
        description="Train PPO on the active, passive or fixed-split 4WD car (SB3 "
        "semantics, one compiled loop). Any TrainConfig field can be set with --set "
        "FIELD=VALUE.",
    )
    p.add_argument("--envs", type=int, help="number of parallel envs")
    p.add_argument(
        "--car",
        choices=CAR_KINDS,
        help="active (steer + 4 wheel torques), passive (steer + pedal: engine and "
        "gearbox) or fixed_split (steer + pedal: the active car's motors and brakes, "
        "the pedal on all four wheels); default active",
    )
    p.add_argument(
        "--track", help="shipped track name or a TORCS XML / TUMFTM CSV path"
    )
    p.add_argument(
        "--preset", help=f"one of {sorted(PRESETS)} (default cpu)", default=None
    )
    p.add_argument("--total-steps", type=int, help="env steps to train for")
    p.add_argument("--seed", type=int)
    p.add_argument("--out", default=None, help="run directory (default runs/<time>)")
    p.add_argument(
        "--resume",
        metavar="DIR",
        help="continue the run in DIR (only --total-steps, --eval-every and "
        "--set for total_steps/eval_every/checkpoint_every may change)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="let a new run replace an earlier run's files in --out",
    )
    p.add_argument("--eval-every", type=int, help="env steps between evaluation laps")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override any config field (JSON value), e.g. --set gamma=0.99",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() (several processes or hosts); "
        "without the three flags below it detects SLURM, Open MPI, Kubernetes or "
        "Cloud TPU, or reads JAX_COORDINATOR_ADDRESS",
    )
    p.add_argument("--coordinator", help="--distributed: HOST:PORT of process 0")
    p.add_argument("--num-processes", type=int, help="--distributed: process count")
    p.add_argument("--process-id", type=int, help="--distributed: this process's rank")
    return p


_FLAGS = (
    ("envs", "num_envs"),
    ("car", "car"),
    ("track", "track"),
    ("total_steps", "total_steps"),
    ("seed", "seed"),
    ("eval_every", "eval_every"),
)


def _overrides(args) -> dict:
    """The config fields given on the command line (flags and ``--set``)."""
    overrides = {}
    for flag, name in _FLAGS:
        value = getattr(args, flag)
        if value is not None:
            overrides[name] = value
    for item in args.set:
        if "=" not in item:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        name, text = item.split("=", 1)
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        if isinstance(value, list):
            value = tuple(value)
        overrides[name.strip().replace("-", "_")] = value
    if isinstance(overrides.get("track"), str):
        overrides["track"] = _track_argument(overrides["track"])
    return overrides


def _track_argument(track: str) -> str:
    """A track path made absolute (so resume and evaluate work from anywhere)."""
    if track in trk.SHIPPED:
        return track
    return str(Path(track).expanduser().resolve())


def config_from_args(args) -> TrainConfig:
    return preset(args.preset or "cpu", **_overrides(args))


def resume_config(args) -> tuple[rundir.RunDir, TrainConfig]:
    """The saved config of ``--resume DIR`` with the changes the flags ask for.

    Raises:
      ValueError: a flag that cannot be used with ``--resume`` (named), or a change
        of a field that is fixed for the run.
    """
    run = rundir.RunDir(args.resume)
    for flag in ("out", "preset"):
        if getattr(args, flag) is not None:
            raise ValueError(
                f"--{flag} cannot be used with --resume (the run stays in "
                f"{run.path} with its saved config)"
            )
    if args.overwrite:
        raise ValueError("--overwrite cannot be used with --resume")
    saved = run.config()
    overrides = _overrides(args)
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"unknown config field(s): {', '.join(unknown)}")
    config = dataclasses.replace(saved, **overrides)
    rundir.check_resumable(saved, config)
    return run, config


def _interrupted_early(run: rundir.RunDir | None) -> int:
    """Ctrl-C before the training loop: say what is on disk; exit status 130."""
    if run is not None and run.has_checkpoint():
        hint = f"its last checkpoint is unchanged: continue with --resume {run.path}"
    elif run is not None and run.exists():
        hint = f"{run.path} has no checkpoint yet: start again with --overwrite"
    else:
        hint = "nothing was written"
    print(f"\ninterrupted before training started; {hint}", file=sys.stderr)
    return 130


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    command = [sys.argv[0], *(sys.argv[1:] if argv is None else argv)]
    xla_cache.enable()
    run = None
    try:
        if args.distributed:
            jax.distributed.initialize(
                coordinator_address=args.coordinator,
                num_processes=args.num_processes,
                process_id=args.process_id,
            )
        elif {args.coordinator, args.num_processes, args.process_id} != {None}:
            raise ValueError(
                "--coordinator, --num-processes and --process-id go with --distributed"
            )
        if args.resume:
            run, config = resume_config(args)
        else:
            config = config_from_args(args)
            run = rundir.RunDir(args.out or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")
        config.validate(len(jax.devices()))
        try:
            ts = train(
                config,
                run.path,
                resume=bool(args.resume),
                progress=not args.no_progress,
                command=command,
                overwrite=args.overwrite,
            )
        except trk.TrackError as e:
            raise ValueError(str(e)) from None
    except (ValueError, TypeError, KeyError, OSError, TrainingError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Only before the training loop (set-up, the first compile): the loop itself
        # turns Ctrl-C into a checkpoint and a normal return.
        return _interrupted_early(run)
    print(f"done: {int(ts.env_steps)} env steps, run directory {run.path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
