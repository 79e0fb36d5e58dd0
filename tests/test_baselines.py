"""The scripted centre-line driver laps brondehach with both cars."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from a4wd_jax import baselines, make_env


@pytest.mark.parametrize("car", ["active", "passive"])
def test_scripted_driver_finishes_a_lap_of_brondehach(car):
    env = make_env(car, "brondehach")
    telemetry, metrics, alive = jax.jit(lambda k: baselines.drive_episode(env, k))(
        jax.random.PRNGKey(0)
    )
    alive = np.asarray(alive)
    last = int(np.nonzero(alive)[0][-1])
    # The paper's episode: 3900 m from a standing start; the driver keeps to the road.
    assert float(metrics["term_finish"][last]) == 1.0
    assert float(telemetry["episode_distance"][last]) >= 3900.0
    lap = float(telemetry["lap_time"][last])
    assert 80.0 < lap < 150.0
    assert np.all(np.isnan(np.asarray(telemetry["lap_time"])[:last]))
    assert np.max(np.abs(np.asarray(telemetry["track_pos"])[alive])) < 1.0
