"""gymnasium adapters for the racing env: `make` (one env) and `make_vec` (batched).

Both run the jitted JAX env and hand numpy float32 arrays in and out. Spaces:
observation ``Box(-inf, inf, (28,), float32)`` (SPEC §1's scaled table), action
``Box(-1, 1, (5,) or (2,), float32)``: (steer, FL, FR, RL, RR) for ``car="active"``,
(steer, pedal) for ``"passive"`` and ``"fixed_split"`` (the adapters'
``action_names``). The env charges Eq. 2 on the action it receives, so a learner
may send values outside the box on purpose (SPEC §4.1); the car is driven by the
clipped action.

``terminated`` is the env's termination (finish, crash, ...), ``truncated`` its time
limit. ``info`` holds the telemetry of SPEC §4.2 and the metrics (reward terms,
``term_*`` flags) as numpy arrays; the single env's ``info["lap_time"]`` is present
only once the lap is finished (instead of NaN).

`make_vec` steps all envs in one compiled call (vmap + auto-reset of
:mod:`a4wd_jax.wrappers`) and resets finished envs in the same step
(``metadata["autoreset_mode"] = SAME_STEP``): ``obs`` is then the new episode's first
observation, ``info["final_obs"]`` [N, 28] the finished one's last (valid where the
mask ``info["_final_obs"]`` is True), while reward, flags and the rest of ``info``
belong to the step that ended the episode.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from a4wd_jax import cars
from a4wd_jax import track as trk
from a4wd_jax.env import OBSERVATION_SIZE, make_env
from a4wd_jax.wrappers import wrap


def _spaces(env) -> tuple[gymnasium.spaces.Box, gymnasium.spaces.Box]:
    obs = gymnasium.spaces.Box(-np.inf, np.inf, (OBSERVATION_SIZE,), np.float32)
    act = gymnasium.spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)
    return obs, act


def _info(state, single: bool = False) -> dict[str, np.ndarray]:
    info = {k: np.asarray(v) for k, v in state.info["telemetry"].items()}
    info.update({k: np.asarray(v) for k, v in state.metrics.items()})
    if single and np.isnan(info["lap_time"]):
        # Present once the lap is finished (NaN would break gymnasium's equality
        # checks of info); the vector env keeps the NaN of the telemetry contract.
        del info["lap_time"]
    return info


def _fresh_state(adapter, seed: int | None):
    """Reset an adapter's JAX env with its next key (restarted from ``seed``)."""
    if seed is not None:
        adapter._key = jax.random.PRNGKey(seed)
    adapter._key, key = jax.random.split(adapter._key)
    return adapter._reset(key)


class RacingGymEnv(gymnasium.Env):
    """One racing env as a ``gymnasium.Env`` (no auto-reset: call `reset` when done).

    Seeding: ``reset(seed=s)`` restarts the env's key from ``s``; later resets
    without a seed draw fresh keys from it.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        car: str | cars.Car = "active",
        track: str | Path | trk.Track = "brondehach",
        **overrides: Any,
    ):
        self.env = make_env(car, track, **overrides)
        self.car = self.env.config.car  # the kind's name, also when given a Car
        self.action_names = self.env.action_names
        self.observation_space, self.action_space = _spaces(self.env)
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step)
        self._key = jax.random.PRNGKey(0)
        self._state = None

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._state = _fresh_state(self, seed)
        return np.asarray(self._state.obs), _info(self._state, single=True)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = jnp.asarray(np.asarray(action, np.float32).reshape(-1))
        self._state = self._step(self._state, action)
        truncated = bool(self._state.info["truncation"] > 0)
        terminated = bool(self._state.done > 0) and not truncated
        return (
            np.asarray(self._state.obs),
            float(self._state.reward),
            terminated,
            truncated,
            _info(self._state, single=True),
        )


class RacingVectorEnv(VectorEnv):
    """``num_envs`` racing envs stepped by one compiled call, same-step auto-reset."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        car: str | cars.Car = "active",
        track: str | Path | trk.Track = "brondehach",
        **overrides: Any,
    ):
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.env = make_env(car, track, **overrides)
        self.car = self.env.config.car  # the kind's name, also when given a Car
        self.action_names = self.env.action_names
        self.batched = wrap(self.env, num_envs)
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(self.env)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(
            self.single_action_space, num_envs
        )
        self._reset = jax.jit(self.batched.reset)
        self._step = jax.jit(self.batched.step)
        self._key = jax.random.PRNGKey(0)
        self._state = None

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._state = _fresh_state(self, seed)
        return np.asarray(self._state.obs), _info(self._state)

    def step(self, actions) -> tuple[np.ndarray, ...]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, np.float32).reshape(self.num_envs, -1)
        self._state = self._step(self._state, jnp.asarray(actions))
        truncated = np.asarray(self._state.info["truncation"]) > 0
        done = np.asarray(self._state.done) > 0
        info = _info(self._state)
        info["final_obs"] = np.asarray(self._state.info["final_obs"])
        info["_final_obs"] = done
        return (
            np.asarray(self._state.obs),
            np.asarray(self._state.reward),
            done & ~truncated,
            truncated,
            info,
        )


def make(
    car: str = "active", track: str | Path | trk.Track = "brondehach", **overrides: Any
) -> RacingGymEnv:
    """A ``gymnasium.Env`` for one car (see `a4wd_jax.env.make_env` for options)."""
    return RacingGymEnv(car, track, **overrides)


def make_vec(
    num_envs: int,
    car: str = "active",
    track: str | Path | trk.Track = "brondehach",
    **overrides: Any,
) -> RacingVectorEnv:
    """A ``gymnasium.vector.VectorEnv`` of ``num_envs`` envs, one compiled step."""
    return RacingVectorEnv(num_envs, car, track, **overrides)
