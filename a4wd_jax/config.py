"""Training configuration: one frozen dataclass and its presets.

:class:`TrainConfig` holds every setting of a run (saved as ``config.json``, checked by
``TrainConfig.validate``, any field settable by ``--set FIELD=VALUE``); :data:`PRESETS`
and :func:`preset` give its three presets: ``paper``, the study's settings exactly
(SPEC §1, the paper's "Training parameters" table, SB3 defaults where it is silent;
``--envs N`` keeps its 49,152 samples per rollout); ``cpu``, what trains well on 2 CPU
cores (no value clipping, rewards scaled by 0.1 for the learner, an entropy
coefficient of 0.001, a tenth of the paper's weight, and a 256-256 trunk, chosen by
the levers stage); ``tiny``, for tests. Every
preset sends the env SB3's action, ``clip(sample, -1, 1)``, with the unclipped sample
kept for the log-probability (``policy_dist="clipped_gaussian"``, SPEC §1, §5).

Details (the presets' figures, why ``cpu`` differs, the options measured against the
default): docs/training.md, "Presets" and "Action path".
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

from a4wd_jax import car_torcs, cars
from a4wd_jax.cars import KINDS as CAR_KINDS
from a4wd_jax.distributions import BRAX_MIN_STD, GAUSSIAN, check_kind

PAPER_ROLLOUT = 24 * 2048  # samples per rollout in the study


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of a training run (saved as ``config.json`` in the run directory).

    Structural fields (env count, steps, layer sizes) fix compiled shapes.
    """

    preset: str = "cpu"
    # What is trained.
    car: str = "active"  # "active" | "passive" | "fixed_split" (a4wd_jax.cars.KINDS)
    track: str = "brondehach"  # shipped name or a path to a TORCS XML / TUMFTM CSV
    skid_factor: float = 0.0  # [-] TORCS tyre skid factor (0 = "pro")
    # A TORCS car file whose figures replace car7-trb1's (`car_torcs.read_car`;
    # car7's fill what it lacks); "" is car7-trb1.
    car_file: str = ""
    start: str = "standing"  # env start: "standing" | "random"
    finish_distance: float = 3900.0  # [m] episode distance of the finish (paper)
    time_limit: float = 150.0  # [s] episode time limit (truncation)
    # Rollout.
    num_envs: int = 2048
    rollout_steps: int = 16  # agent steps per env per iteration
    stagger_steps: int = 200  # envs start at random offsets in [0, this) (SPEC §5)
    # PPO (SB3 semantics, see a4wd_jax.ppo).
    num_epochs: int = 4
    minibatch_size: int = 4096
    gamma: float = 0.995
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    clip_value: float | None = None  # SB3 clip_range_vf; None = no value clipping
    ent_coef: float = 0.001  # a tenth of the paper's 0.01 (see the module docstring)
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    adam_eps: float = 1e-5
    lr_start: float = 3e-4
    lr_end: float = 0.5e-4
    lr_horizon: float = 5e7  # [env steps] where the rate reaches lr_end; 0: total_steps
    normalize_advantage: bool = True
    reward_scale: float = 0.1  # rewards multiplied by this for the learner only
    # Network.
    # 256-256 (+256), chosen by the levers stage (experiments/RESULTS.md §4, issue
    # 22) over 128-128 (+128), the preset's network until 2026-12-23.
    trunk: tuple[int, ...] = (256, 256)
    value_layers: tuple[int, ...] = (256,)
    log_std_init: float = 0.0
    # Exploration (a4wd_jax.networks): where the Gaussian's spread comes from.
    std_head: str = "parameter"  # "parameter" (SB3) | "network" (state-dependent)
    use_sde: bool = False  # generalised state-dependent exploration (SB3 use_sde)
    sde_sample_freq: int = -1  # agent steps between gSDE resamples; -1: per rollout
    full_std: bool = True  # gSDE: one sigma per (feature, action component)
    learn_features: bool = False  # gSDE: the spread's gradient reaches the trunk
    # A ceiling on the Gaussian's std, linear in env steps from std_cap_start to
    # std_cap_end over std_cap_horizon (0: total_steps); std_cap_start 0: none.
    std_cap_start: float = 0.0
    std_cap_end: float = 0.0
    std_cap_horizon: float = 0.0
    # Action distribution and observation normalisation (a4wd_jax.distributions,
    # a4wd_jax.normalization).
    policy_dist: str = "clipped_gaussian"
    normalize_obs: bool = False
    # Run.
    total_steps: int = 20_000_000  # [env steps]
    seed: int = 0
    eval_every: int = 500_000  # [env steps] between evaluations (a4wd_jax.train)
    eval_laps: int = 5  # deterministic laps per evaluation, starts offset laterally
    eval_offset: float = 0.001  # [m] largest lateral start offset of those laps
    eval_sampled_laps: int = 5  # sampled (exploring) laps per evaluation
    checkpoint_every: int = 50  # [iterations]
    iterations_per_call: int = 1  # iterations compiled into one call

    @property
    def batch_size(self) -> int:
        """Samples per iteration."""
        return self.num_envs * self.rollout_steps

    @property
    def num_minibatches(self) -> int:
        return self.batch_size // self.minibatch_size

    @property
    def lr_steps(self) -> float:
        """[env steps] the learning-rate schedule's horizon (``lr_horizon``, or the
        run's budget where it is 0)."""
        return float(self.lr_horizon or self.total_steps)

    @property
    def std_cap_steps(self) -> float:
        """[env steps] the std ceiling's horizon (``std_cap_horizon`` or the
        budget)."""
        return float(self.std_cap_horizon or self.total_steps)

    @property
    def env_options(self) -> dict:
        """The keyword arguments of ``env.make_env`` this config sets: the one
        place that maps a training config to its env (the trainer's and SB3's).
        ``car`` is the `cars.Car` this config trains (:meth:`car_value`: the kind's
        figures, or ``car_file``'s), built here and passed down as a value."""
        return {
            "car": self.car_value(),
            "track": self.track,
            "skid_factor": self.skid_factor,
            "start": self.start,
            "finish_distance": self.finish_distance,
            "time_limit": self.time_limit,
        }

    def car_value(self) -> cars.Car:
        """The car this config trains, as one value: kind ``car`` with car7-trb1's
        figures, or those of ``car_file`` (car7's filling what the file lacks).

        Raises:
          a4wd_jax.car_torcs.CarFileError (a ValueError): the file cannot be read.
        """
        if not self.car_file:
            return cars.build(self.car, self.skid_factor)
        figures, _ = car_torcs.read_car(self.car_file, fallback=cars.CAR7)
        source = Path(self.car_file).name
        return cars.build(self.car, self.skid_factor, figures, source=source)

    def check_types(self) -> TrainConfig:
        """Raise ValueError naming the first field whose value has the wrong type."""
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            want = _TYPES[field.type]
            if field.type == "float | None" and value is None:
                continue
            ok = isinstance(value, want) and not (
                isinstance(value, bool) and want in (int, (int, float))
            )
            if ok and want is tuple:
                ok = all(isinstance(v, int) and not isinstance(v, bool) for v in value)
            if not ok:
                raise ValueError(
                    f"{field.name} must be {_TYPE_NAMES[field.type]}, got {value!r}"
                )
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{field.name} must be finite, got {value!r}")
        return self

    def validate(self, num_devices: int = 1) -> TrainConfig:
        """Raise ValueError naming the first bad field; return self."""
        self.check_types()
        positive = (
            "num_envs",
            "rollout_steps",
            "num_epochs",
            "minibatch_size",
            "total_steps",
            "eval_every",
            "checkpoint_every",
            "iterations_per_call",
            "eval_laps",
        )
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name in (
            "gamma",
            "gae_lambda",
            "clip_eps",
            "ent_coef",
            "vf_coef",
            "max_grad_norm",
            "adam_eps",
            "lr_start",
            "lr_end",
            "lr_horizon",
            "reward_scale",
            "skid_factor",
            "finish_distance",
            "time_limit",
            "log_std_init",
            "std_cap_start",
            "std_cap_end",
            "std_cap_horizon",
            "eval_offset",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a number, got {value!r}")
        for name in ("seed", "stagger_steps", "sde_sample_freq", "eval_sampled_laps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name} must be an integer, got {value!r}")
        if self.clip_value is not None and not (
            isinstance(self.clip_value, int | float) and self.clip_value > 0
        ):
            raise ValueError(f"clip_value must be None or > 0, got {self.clip_value!r}")
        for name in ("clip_eps", "max_grad_norm", "adam_eps", "reward_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not all(
            isinstance(w, int) and w > 0 for w in (*self.trunk, *self.value_layers)
        ):
            raise ValueError("trunk and value_layers must be positive integer widths")
        # Step counters are int32 on the device.
        if self.total_steps + self.iterations_per_call * self.batch_size >= 2**31:
            raise ValueError(
                f"total_steps {self.total_steps} is too large: the step counter is "
                "int32 (at most about 2.1e9 env steps per run)"
            )
        check_kind(self.policy_dist)
        for name in ("normalize_obs", "normalize_advantage"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"{name} must be true or false, got {getattr(self, name)!r}"
                )
        if self.car not in CAR_KINDS:
            raise ValueError(f"car must be one of {list(CAR_KINDS)}, got {self.car!r}")
        if self.car_file:  # read now, so a bad file stops the run before it starts
            try:
                self.car_value()
            except car_torcs.CarFileError as e:
                raise ValueError(f"car_file: {e}") from None
        if self.batch_size % self.minibatch_size:
            raise ValueError(
                f"num_envs * rollout_steps = {self.batch_size} is not a multiple of "
                f"minibatch_size {self.minibatch_size}"
            )
        if self.num_envs % num_devices or self.minibatch_size % num_devices:
            raise ValueError(
                f"num_envs ({self.num_envs}) and minibatch_size "
                f"({self.minibatch_size}) must divide over the {num_devices} devices"
            )
        for name in ("gamma", "gae_lambda"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {getattr(self, name)}")
        if self.stagger_steps < 0:
            raise ValueError(f"stagger_steps must be >= 0, got {self.stagger_steps}")
        if not (self.lr_start > 0 and self.lr_end > 0 and self.lr_horizon >= 0):
            raise ValueError(
                "lr_start and lr_end must be positive and lr_horizon >= 0 (0: the "
                "run's total_steps)"
            )
        self._validate_exploration()
        return self

    def _validate_exploration(self) -> None:
        """The exploration fields: each option with the distributions it fits."""
        if self.std_head not in ("parameter", "network"):
            raise ValueError(
                f"std_head must be 'parameter' or 'network', got {self.std_head!r}"
            )
        if self.std_head == "network" and self.policy_dist not in GAUSSIAN:
            raise ValueError(
                f"std_head='network' needs a Gaussian policy_dist {GAUSSIAN}, got "
                f"{self.policy_dist!r} (brax_tanh_normal and beta take their spread "
                "from the network already)"
            )
        for name in ("use_sde", "full_std", "learn_features"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"{name} must be true or false, got {getattr(self, name)!r}"
                )
        if self.use_sde:
            if self.policy_dist not in ("clipped_gaussian", "unclipped_gaussian"):
                raise ValueError(
                    "use_sde needs policy_dist 'clipped_gaussian' or "
                    f"'unclipped_gaussian' (SB3 without squash_output), got "
                    f"{self.policy_dist!r}"
                )
            if self.std_head != "parameter":
                raise ValueError(
                    "use_sde sets the spread itself: std_head must be 'parameter'"
                )
        if self.policy_dist == "brax_tanh_normal" and not (
            math.exp(self.log_std_init) > BRAX_MIN_STD
        ):
            raise ValueError(
                f"brax_tanh_normal's scale is softplus(raw) + {BRAX_MIN_STD}: "
                f"log_std_init must be above log({BRAX_MIN_STD}), got "
                f"{self.log_std_init}"
            )
        if self.sde_sample_freq == 0 or self.sde_sample_freq < -1:
            raise ValueError(
                "sde_sample_freq must be -1 (once per rollout) or a positive number "
                f"of agent steps, got {self.sde_sample_freq}"
            )
        cap = (self.std_cap_start, self.std_cap_end, self.std_cap_horizon)
        if any(c < 0 for c in cap):
            raise ValueError(f"std_cap_start/end/horizon must be >= 0, got {cap}")
        if self.std_cap_start > 0:
            if not self.std_cap_end > 0:
                raise ValueError("std_cap_end must be > 0 where std_cap_start is set")
            if self.policy_dist not in GAUSSIAN or self.use_sde:
                raise ValueError(
                    f"a std ceiling needs a Gaussian policy_dist {GAUSSIAN} without "
                    f"use_sde, got {self.policy_dist!r}, use_sde={self.use_sde}"
                )
        elif self.std_cap_end > 0:
            raise ValueError("std_cap_end is set but std_cap_start is 0 (no ceiling)")
        if self.eval_sampled_laps < 0:
            raise ValueError(
                f"eval_sampled_laps must be >= 0, got {self.eval_sampled_laps}"
            )
        if not self.eval_offset >= 0:
            raise ValueError(f"eval_offset must be >= 0 [m], got {self.eval_offset}")

    def to_json(self) -> str:
        return json.dumps(
            dataclasses.asdict(self), indent=2, sort_keys=True, allow_nan=False
        )

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        """Parse ``to_json``'s output.

        ValueError on unknown fields or a config older than ``policy_dist``; other
        missing fields take today's defaults.
        """
        data = json.loads(text)
        known = {f.name for f in dataclasses.fields(cls)}
        if set(data) - known:
            raise ValueError(f"unknown config field(s): {sorted(set(data) - known)}")
        if "policy_dist" not in data:
            raise ValueError(
                "the config has no policy_dist: it was written before SB3's action "
                "path (its run sent unclipped samples); convert the run with "
                "experiments/convert_checkpoints.py"
            )
        for name in ("trunk", "value_layers"):
            if name in data:
                data[name] = tuple(data[name])
        return cls(**data)


# The annotation of each field (a string: postponed annotations) -> accepted types.
_TYPES = {
    "str": str,
    "int": int,
    "bool": bool,
    "float": (int, float),
    "float | None": (int, float),
    "tuple[int, ...]": tuple,
}
_TYPE_NAMES = {
    "str": "a string",
    "int": "an integer",
    "bool": "true or false",
    "float": "a number",
    "float | None": "a number or null",
    "tuple[int, ...]": "a list of integers",
}

PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(
        preset="paper",
        num_envs=24,
        rollout_steps=2048,
        stagger_steps=200,
        num_epochs=10,
        minibatch_size=512,
        gamma=0.995,
        gae_lambda=0.95,
        clip_eps=0.2,
        clip_value=0.2,
        ent_coef=0.01,
        vf_coef=0.5,
        max_grad_norm=0.5,
        adam_eps=1e-5,
        lr_start=2.5e-4,
        lr_end=0.5e-4,
        lr_horizon=1.5e9,
        reward_scale=1.0,
        trunk=(300, 600, 600),
        value_layers=(600,),
        total_steps=1_500_000_000,
        eval_every=240_000,
        checkpoint_every=10,
    ),
    "cpu": TrainConfig(preset="cpu"),
    "tiny": TrainConfig(
        preset="tiny",
        num_envs=8,
        rollout_steps=16,
        stagger_steps=8,
        num_epochs=2,
        minibatch_size=32,
        trunk=(32, 32),
        value_layers=(32,),
        lr_start=1e-3,
        lr_end=1e-3,
        lr_horizon=1e6,
        total_steps=1024,
        eval_every=512,
        checkpoint_every=2,
    ),
}


def preset(name: str, **overrides) -> TrainConfig:
    """A preset with fields overridden; ``num_envs`` keeps the paper's rollout size.

    Raises:
      ValueError: unknown preset or field, or a rollout size that does not divide.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: expected one of {sorted(PRESETS)}")
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"unknown config field(s): {', '.join(unknown)}")
    base = PRESETS[name]
    if name == "paper" and "num_envs" in overrides and "rollout_steps" not in overrides:
        n = overrides["num_envs"]
        if not isinstance(n, int) or n <= 0 or PAPER_ROLLOUT % n:
            raise ValueError(
                f"--envs {n}: the paper preset keeps {PAPER_ROLLOUT} samples per "
                "rollout, so the env count must divide it"
            )
        overrides = {**overrides, "rollout_steps": PAPER_ROLLOUT // n}
    return dataclasses.replace(base, **overrides)
