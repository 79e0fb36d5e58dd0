"""The learner's levers (issue 22): gSDE, the state-dependent std heads, brax's
tanh-normal, the std ceiling, the learning-rate horizon, and the evaluation that
drives offset and sampled laps. Every expected value is worked out here by hand
(numpy / scipy), not read back from the implementation."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from a4wd_jax import config as cfg
from a4wd_jax import distributions as dist
from a4wd_jax import env as env_mod
from a4wd_jax import lap_results, networks, ppo, train
from a4wd_jax.networks import ActorCritic

A = 5


def _model(**kw) -> tuple[ActorCritic, dict, jax.Array]:
    model = ActorCritic(action_size=A, trunk=(16, 16), value_layers=(8,), **kw)
    obs = jax.random.uniform(jax.random.PRNGKey(1), (7, 28), minval=-1.0, maxval=1.0)
    params = model.init(jax.random.PRNGKey(0), obs)
    return model, params, obs


def _features(params, obs) -> np.ndarray:
    """The trunk's last ReLU features, by hand from the weights."""
    x = np.asarray(obs, np.float64)
    for name in ("trunk_0", "trunk_1"):
        layer = params["params"][name]
        x = np.maximum(x @ np.asarray(layer["kernel"]) + np.asarray(layer["bias"]), 0)
    return x


# gSDE ---------------------------------------------------------------------------


@pytest.mark.parametrize("full_std", [True, False])
def test_gsde_spread_log_prob_and_entropy_are_sb3s_formulas(full_std):
    """SB3 StateDependentNoiseDistribution: sigma_a(s) = sqrt(sum_j z_j^2 s_ja^2 +
    1e-6), the action Normal(mean, sigma(s)); log-prob and entropy are the Normal's."""
    model, params, obs = _model(use_sde=True, full_std=full_std, log_std_init=-0.5)
    # Move the parameter off its constant start so that the columns differ.
    shape = params["params"]["sde_log_std"].shape
    assert shape == ((16, A) if full_std else (16, 1))
    log_sigma = -0.5 + 0.3 * np.sin(np.arange(np.prod(shape))).reshape(shape)
    params = {"params": {**params["params"], "sde_log_std": jnp.asarray(log_sigma)}}
    head, _, latent = model.apply(params, obs, with_latent=True)
    z = _features(params, obs)
    np.testing.assert_allclose(np.asarray(latent), z, rtol=1e-5, atol=1e-6)
    sigma = np.broadcast_to(np.exp(log_sigma), (16, A))
    want_std = np.sqrt(z**2 @ sigma**2 + 1e-6)
    mean, log_std = dist.split_head(head)
    np.testing.assert_allclose(np.exp(np.asarray(log_std)), want_std, rtol=1e-5)
    x = np.asarray(mean) + 0.3 * want_std * np.cos(np.arange(7 * A)).reshape(7, A)
    want_lp = stats.norm.logpdf(x, np.asarray(mean), want_std).sum(-1)
    got = dist.log_prob("clipped_gaussian", head, jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), want_lp, rtol=1e-5, atol=1e-4)
    want_h = stats.norm.entropy(scale=want_std).sum(-1)
    got_h = dist.entropy("clipped_gaussian", head, jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(got_h), want_h, rtol=1e-5, atol=1e-5)


def test_gsde_noise_has_the_spread_the_log_prob_assumes():
    """z @ E with E ~ N(0, sigma^2) has variance sum_j z_j^2 sigma_j^2: 20,000
    matrices, the sample variance within 4 standard errors (var of a variance
    estimate: 2 v^2 / (n - 1))."""
    model, params, obs = _model(use_sde=True, log_std_init=-1.0)
    head, _, latent = model.apply(params, obs[:1], with_latent=True)
    n = 20_000
    matrices = networks.sde_matrices(params, A, jax.random.PRNGKey(3), n)
    assert matrices.shape == (n, 16, A)
    noise = networks.sde_noise(jnp.broadcast_to(latent, (n, 16)), matrices)
    want = np.exp(2 * np.asarray(dist.split_head(head)[1][0])) - 1e-6
    got = np.var(np.asarray(noise, np.float64), axis=0, ddof=1)
    np.testing.assert_allclose(got, want, rtol=4 * math.sqrt(2 / (n - 1)))


@pytest.mark.parametrize("learn_features", [False, True])
def test_gsde_features_reach_the_spread_only_with_learn_features(learn_features):
    """SB3 detaches the features of the spread unless learn_features: the entropy
    (a function of the spread alone) then has no gradient in the trunk."""
    model, params, obs = _model(use_sde=True, learn_features=learn_features)

    def entropy(p):
        head = model.apply(p, obs)[0]
        return jnp.sum(dist.entropy("clipped_gaussian", head, jax.random.PRNGKey(0)))

    grads = jax.grad(entropy)(params)["params"]
    trunk = float(jnp.sum(jnp.abs(grads["trunk_1"]["kernel"])))
    assert (trunk > 0.0) == learn_features
    assert float(jnp.sum(jnp.abs(grads["sde_log_std"]))) > 0.0


def test_gsde_matrices_are_redrawn_every_sde_sample_freq_steps():
    _, params, _ = _model(use_sde=True)
    config = cfg.preset("tiny", use_sde=True, sde_sample_freq=3, trunk=(16, 16))
    noise = ppo.SdeNoise(params, A, 4, config)
    first = noise.start(jax.random.PRNGKey(0))
    for t, redrawn in ((0, False), (1, False), (2, False), (3, True), (6, True)):
        got = noise.at(first, jnp.asarray(t), jax.random.PRNGKey(t + 10))
        assert bool(jnp.any(got != first)) == redrawn, t
    per_rollout = ppo.SdeNoise(params, A, 4, cfg.preset("tiny", use_sde=True))
    same = per_rollout.at(first, jnp.asarray(16), jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.asarray(same), np.asarray(first))


def test_gsde_rollout_samples_mean_plus_feature_noise():
    """Within a rollout (one matrix per env, sde_sample_freq -1) every stored sample
    is mean(s) + z(s) @ E_env: the residual is linear in the features with one E per
    env, which least squares over the rollout's steps recovers exactly."""
    config = cfg.preset(
        "tiny",
        use_sde=True,
        num_envs=4,
        rollout_steps=32,
        trunk=(8, 8),
        minibatch_size=32,
        stagger_steps=0,
    ).validate()
    trainer = train.Trainer(config)
    ts = trainer.init(0)
    _, _, tr, _, _ = ppo.rollout(
        trainer.batched_env,
        trainer.model.apply,
        ts.params,
        ts.env_state,
        ts.obs_stats,
        jax.random.PRNGKey(5),
        config,
    )
    head, _, z = trainer.model.apply(ts.params, tr.obs, with_latent=True)
    resid = np.asarray(tr.action - dist.split_head(head)[0], np.float64)
    z = np.asarray(z, np.float64)
    for b in range(4):
        e, *_ = np.linalg.lstsq(z[:, b], resid[:, b], rcond=None)
        np.testing.assert_allclose(z[:, b] @ e, resid[:, b], atol=2e-5)


# State-dependent heads ----------------------------------------------------------


def test_network_std_head_starts_at_log_std_init_and_depends_on_the_state():
    model, params, obs = _model(std_head="network", log_std_init=-0.7)
    head, _ = model.apply(params, obs)
    log_std = np.asarray(dist.split_head(head)[1])
    # Kernel gain 0.01 and bias -0.7: within 0.01 |z| of -0.7, and not constant.
    bound = 0.01 * np.linalg.norm(_features(params, obs), axis=-1, keepdims=True)
    assert np.all(np.abs(log_std + 0.7) <= bound + 1e-6)
    assert np.ptp(log_std[:, 0]) > 0
    assert "log_std" not in params["params"]


def test_brax_tanh_normal_is_softplus_scale_and_tanh_density():
    model, params, obs = _model(policy_dist="brax_tanh_normal", log_std_init=-1.0)
    head, _ = model.apply(params, obs)
    mean, raw = (np.asarray(h, np.float64) for h in dist.split_head(head))
    sigma = np.log1p(np.exp(raw)) + 1e-3  # brax: softplus(scale) + min_std
    # At initialisation the scale is exp(log_std_init) (kernel gain 0.01).
    np.testing.assert_allclose(sigma, math.exp(-1.0), atol=0.02)
    np.testing.assert_allclose(
        np.asarray(dist.action_std("brax_tanh_normal", head)), sigma, rtol=1e-5
    )
    u = mean + sigma * np.linspace(-2, 2, 7 * A).reshape(7, A)
    # Density of a = tanh(u): N(u) / (1 - tanh(u)^2).
    want = (stats.norm.logpdf(u, mean, sigma) - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    got = dist.log_prob("brax_tanh_normal", head, jnp.asarray(u, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(
        np.asarray(dist.mode_action("brax_tanh_normal", head)),
        np.tanh(mean),
        rtol=1e-5,
        atol=1e-7,
    )
    a = dist.to_action("brax_tanh_normal", jnp.asarray(u, jnp.float32))
    assert float(jnp.max(jnp.abs(a))) < 1.0


# The std ceiling and the learning-rate horizon -----------------------------------


def test_std_ceiling_falls_linearly_and_caps_the_log_std():
    config = cfg.preset(
        "tiny", std_cap_start=1.0, std_cap_end=0.1, total_steps=1000
    ).validate()
    for steps, want in ((0, 1.0), (250, 0.775), (500, 0.55), (1000, 0.1), (4000, 0.1)):
        assert float(ppo.std_cap(jnp.asarray(steps), config)) == pytest.approx(want)
    half = cfg.preset(
        "tiny", std_cap_start=1.0, std_cap_end=0.1, std_cap_horizon=500.0
    ).validate()
    assert float(ppo.std_cap(jnp.asarray(250), half)) == pytest.approx(0.55)
    assert math.isinf(float(ppo.std_cap(jnp.asarray(0), cfg.preset("tiny"))))

    def apply(params, obs):
        head = jnp.concatenate([obs, jnp.log(jnp.asarray([[0.05, 0.3, 2.0]]))], -1)
        return head, jnp.zeros(1)

    capped = ppo.with_std_cap(apply, jnp.asarray(0.2), config)
    head, _ = capped(None, jnp.asarray([[0.1, -0.2, 0.3]]))
    np.testing.assert_allclose(np.asarray(head[0, :3]), [0.1, -0.2, 0.3])
    np.testing.assert_allclose(np.exp(np.asarray(head[0, 3:])), [0.05, 0.2, 0.2])
    assert ppo.with_std_cap(apply, jnp.asarray(0.2), cfg.preset("tiny")) is apply


def test_std_ceiling_binds_in_training(tmp_path):
    config = cfg.preset(
        "tiny", std_cap_start=0.5, std_cap_end=0.25, total_steps=512
    ).validate()
    trainer = train.Trainer(config)
    ts = trainer.init(0)
    for i in range(3):
        before = int(ts.env_steps)
        ts, m = trainer.run(ts)
        cap = 0.5 - 0.25 * before / 512
        assert float(m["std_cap"][0]) == pytest.approx(cap)
        # log_std_init 0 (std 1) lies above the ceiling: every component sits on it.
        np.testing.assert_allclose(np.asarray(m["policy_std"][0]), cap, rtol=1e-5)
        assert i < 2 or float(m["entropy"][0]) < A * (0.5 + 0.5 * math.log(2 * math.pi))


def test_a_budget_horizon_keeps_the_budget_on_resume():
    """lr_horizon 0 (or a ceiling over the budget) ties the schedule to
    total_steps: changing it on resume would bend the schedule mid-run."""
    from a4wd_jax import rundir

    for fields in ({"lr_horizon": 0.0}, {"std_cap_start": 1.0, "std_cap_end": 0.1}):
        old = cfg.preset("tiny", total_steps=1000, **fields)
        new = cfg.preset("tiny", total_steps=2000, **fields)
        with pytest.raises(rundir.RunDirError, match="total_steps cannot change"):
            rundir.check_resumable(old, new)
    explicit = {"std_cap_start": 1.0, "std_cap_end": 0.1, "std_cap_horizon": 500.0}
    old = cfg.preset("tiny", total_steps=1000, **explicit)
    new = cfg.preset("tiny", total_steps=2000, **explicit)
    assert rundir.check_resumable(old, new) == {"total_steps": [1000, 2000]}


def test_learning_rate_horizon_zero_is_the_run_budget():
    config = cfg.preset(
        "tiny", lr_start=3e-4, lr_end=1e-4, lr_horizon=0.0, total_steps=2000
    ).validate()
    assert config.lr_steps == 2000.0
    assert float(ppo.learning_rate(jnp.asarray(1000), config)) == pytest.approx(2e-4)
    assert float(ppo.learning_rate(jnp.asarray(5000), config)) == pytest.approx(1e-4)


@pytest.mark.parametrize(
    "changes, words",
    [
        ({"std_head": "network", "policy_dist": "beta"}, "std_head='network'"),
        ({"std_head": "wide"}, "std_head must be"),
        ({"use_sde": True, "policy_dist": "tanh_gaussian"}, "use_sde needs"),
        ({"use_sde": True, "std_head": "network"}, "std_head must be 'parameter'"),
        ({"use_sde": True, "sde_sample_freq": 0}, "sde_sample_freq"),
        ({"std_cap_end": 0.1}, "std_cap_start is 0"),
        ({"std_cap_start": 1.0}, "std_cap_end must be > 0"),
        ({"std_cap_start": 1.0, "std_cap_end": 0.1, "use_sde": True}, "ceiling"),
        ({"lr_horizon": -1.0}, "lr_horizon >= 0"),
        ({"eval_laps": 0}, "eval_laps"),
        ({"eval_offset": -0.001}, "eval_offset"),
        ({"policy_dist": "brax_tanh_normal", "log_std_init": -8.0}, "above log"),
    ],
)
def test_bad_lever_settings_are_named(changes, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(")):
        cfg.preset("tiny", **changes).validate()


# The evaluation's offset and sampled laps ------------------------------------------


def test_offset_start_is_the_standing_start_moved_sideways():
    env = env_mod.make_env("active")
    zero = jnp.float32(0.0)
    standing = env.reset(jax.random.PRNGKey(0))
    moved = env_mod.start_state(
        env.params, env.track, env.config, zero, jnp.float32(0.001), zero, zero
    )
    c0, c1 = standing.pipeline_state.car, moved.pipeline_state.car
    heading = float(c0.yaw)
    dx, dy = float(c1.x - c0.x), float(c1.y - c0.y)
    # 1 mm to the left of the heading: (-sin, cos) * 0.001, to float32 resolution
    # of coordinates of order 100 m (ulp 8e-6 m).
    np.testing.assert_allclose(
        [dx, dy], [-math.sin(heading) * 1e-3, math.cos(heading) * 1e-3], atol=2e-5
    )
    assert float(c1.yaw) == float(c0.yaw) and float(c1.vx) == 0.0
    assert float(moved.pipeline_state.d) == pytest.approx(1e-3, abs=2e-5)
    assert float(moved.pipeline_state.s) == pytest.approx(0.0, abs=2e-5)


def test_median_lap_counts_unfinished_laps_as_infinitely_slow():
    def laps(*times):
        return [{"finished": t is not None, "lap_time": t or math.nan} for t in times]

    assert lap_results.median_lap(laps(80.0, 81.0, 90.0, None, None)) == 90.0
    assert math.isinf(lap_results.median_lap(laps(80.0, 81.0, None, None, None)))
    assert lap_results.median_lap(laps(80.0, 82.0)) == 81.0
    assert math.isinf(lap_results.median_lap(laps(80.0, None)))
    assert math.isinf(lap_results.median_lap([]))


def test_evaluation_summary_by_hand():
    def lap(t, d):
        return {
            "finished": t is not None,
            "lap_time": t if t else math.nan,
            "distance": d,
            "steps": 10,
            "reason": "term_finish" if t else "x",
        }

    det = [
        lap(84.0, 3900),
        lap(85.0, 3900),
        lap(None, 1200),
        lap(84.5, 3900),
        lap(86.0, 3900),
    ]
    smp = [lap(88.2, 3900), lap(None, 500), lap(87.9, 3900)]
    std = np.array([[0.1, 0.4], [0.3, 0.2]])
    sat = np.array([[True, False], [True, True], [False, False], [True, False]])
    s = lap_results.evaluation_summary(
        det + smp, 5, [0, -1e-3, -3e-4, 3e-4, 1e-3], std, sat, ("steer", "pedal")
    )
    assert s["lap_time"] == 84.0 and s["finished"]  # the unperturbed lap's own
    assert [x["offset"] for x in s["laps"]] == [0, -1e-3, -3e-4, 3e-4, 1e-3]
    assert s["lap_time_median"] == 85.0  # 84, 84.5, 85, 86, inf
    assert s["finish_rate"] == 0.8
    assert s["lap_spread"] == 2.0
    assert s["lap_time_sampled"] == 88.2  # 87.9, 88.2, inf
    assert s["sampled_finish_rate"] == pytest.approx(2 / 3)
    assert s["sampled_gap"] == pytest.approx(88.2 / 85.0 - 1)
    assert s["eval_std_steer"] == pytest.approx(0.2)
    assert s["eval_std_pedal"] == pytest.approx(0.3)
    assert s["eval_saturated_steer"] == 0.75 and s["eval_saturated_pedal"] == 0.25

    # Three of five deterministic laps off the road: their median is no lap (inf),
    # so the gap to the finite sampled median is undefined, not -1.
    det_off = [lap(84.0, 3900), lap(None, 900), lap(None, 1200), lap(84.5, 3900)]
    s = lap_results.evaluation_summary(
        [*det_off, lap(None, 800), *smp], 5, [0, 1, 2, 3, 4], std, sat, ("a", "b")
    )
    assert math.isinf(s["lap_time_median"]) and s["lap_time_sampled"] == 88.2
    assert math.isnan(s["sampled_gap"])
    # and the other way round: every sampled lap off the road
    s = lap_results.evaluation_summary(
        det + [lap(None, 500)] * 3, 5, [0, 1, 2, 3, 4], std, sat, ("a", "b")
    )
    assert s["lap_time_median"] == 85.0 and math.isinf(s["lap_time_sampled"])
    assert math.isnan(s["sampled_gap"])


def test_eval_offsets_start_with_the_unperturbed_lap_and_never_repeat_it():
    d = 1e-3
    cases = (
        (1, [0.0]),
        (2, [0.0, -d]),
        (3, [0.0, -d, d]),
        (4, [0.0, -d, -d / 3, d / 3]),
        (5, [0.0, -d, -d / 3, d / 3, d]),
        (6, [0.0, -d, -0.6 * d, -0.2 * d, 0.2 * d, 0.6 * d]),
    )
    for k, want in cases:
        trainer = train.Trainer.__new__(train.Trainer)
        trainer.config = cfg.preset("tiny", eval_laps=k)
        got = trainer.eval_offsets()
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-12)
        assert len(set(got.tolist())) == k  # every lap from its own start


def test_the_unperturbed_evaluation_lap_is_the_single_deterministic_lap():
    """Two implementations of one lap: the trainer's single-lap evaluation
    (wrappers.run_episode) and lap 0 of the vmapped offset and sampled laps.

    XLA compiles the batched program's float arithmetic differently (vectorised,
    fused), so the two agree in every discrete outcome and in the trajectory up to
    float32 rounding of coordinates of order 100 m (ulp 8e-6 m): within 1e-4 m, ten
    times below the smallest start offset of the other laps (1 mm here), so a lap
    from an offset start would fail. (Tyre forces near zero slip amplify rounding to
    about 3e-4 relative, so they are not compared.)"""
    config = cfg.preset("tiny", time_limit=15.0, eval_laps=3, eval_sampled_laps=2)
    trainer = train.Trainer(config.validate())
    ts = trainer.init(0)
    ts, _ = trainer.run(ts)
    single = trainer.evaluate(ts.params, ts.obs_stats)
    many = trainer.evaluate_policy(ts.params, ts.obs_stats, env_steps=128)
    for key in ("steps", "reason", "finished"):
        assert many["summary"][key] == single["summary"][key], key
    a, b = single["telemetry"], many["telemetry"]
    for key in ("x", "y", "d", "episode_distance"):
        np.testing.assert_allclose(b[key], a[key], rtol=0, atol=1e-4, err_msg=key)
    for key in ("speed", "yaw"):
        np.testing.assert_allclose(b[key], a[key], rtol=0, atol=1e-5, err_msg=key)
    assert abs(float(b["d"][0] - a["d"][0])) < 1e-5  # lap 0 starts unperturbed
    assert len(many["summary"]["laps"]) == 3
    assert len(many["summary"]["sampled_laps"]) == 2
    assert [x["offset"] for x in many["summary"]["laps"]] == pytest.approx(
        [0.0, -1e-3, 1e-3]
    )
