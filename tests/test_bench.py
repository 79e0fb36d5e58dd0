"""The throughput benchmark's analytic parts (its timings are never asserted)."""

import importlib.util
import json
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "experiments" / "bench"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def bench_run():
    return _load("run")


def bench_measures():
    return _load("bench_measures")


def bench_torcs():
    return _load("bench_torcs")


def test_network_flops_of_the_paper_preset_by_hand():
    # 28 observations -> 300 -> 600 -> 600 shared, a 5-action head, a 600 value
    # layer and the value output: multiply-adds per sample, 2 FLOPs each.
    macs = 28 * 300 + 300 * 600 + 600 * 600 + 600 * 5 + 600 * 600 + 600 * 1
    flops = bench_measures().network_flops("paper")
    assert flops["forward_flops_per_sample"] == 2 * macs == 1_824_000
    # One rollout forward pass, then 10 epochs of forward + backward (3 passes).
    assert flops["flops_per_env_step"] == 2 * macs * (1 + 3 * 10)


def test_network_flops_of_the_cpu_preset_by_hand():
    # 28 observations -> 256 -> 256 -> 5 actions, and the value path 256 -> 256 -> 1
    macs = 28 * 256 + 256 * 256 + 256 * 5 + 256 * 256 + 256 * 1
    flops = bench_measures().network_flops("cpu")
    assert flops["flops_per_env_step"] == 2 * macs * (1 + 3 * 4)


def test_brax_network_flops_by_hand():
    # brax's closest networks: policy 28 -> 300 -> 600 -> 600 -> 10 (location and
    # scale per action), value 28 -> 600 -> 600 -> 1, both from the observation.
    policy = 28 * 300 + 300 * 600 + 600 * 600 + 600 * 10
    value = 28 * 600 + 600 * 600 + 600 * 1
    flops = bench_measures().brax_flops()
    assert flops["forward_flops_per_sample"] == 2 * (policy + value)
    # Its value path is the closest to ours: 377,400 multiply-adds against 360,600.
    assert abs(value - (600 * 600 + 600)) / (600 * 600 + 600) < 0.05


def test_spread_and_paired_ratios_by_hand():
    run = bench_run()
    s = run.spread([3.0, 1.0, 2.0, 10.0])
    assert (s["min"], s["median"], s["max"], s["n"]) == (1.0, 2.5, 10.0, 4)
    # Paired: (8/2, 9/3, 10/2) = (4, 3, 5), not the ratio of the medians (9 / 2).
    r = run.paired_ratios([8.0, 9.0, 10.0], [2.0, 3.0, 2.0])
    assert (r["min"], r["median"], r["max"]) == (3.0, 4.0, 5.0)
    with pytest.raises(ValueError, match="numerators"):
        run.paired_ratios([1.0], [1.0, 2.0])


def test_verdict_needs_three_repeats_and_reads_the_median():
    run = bench_run()
    assert run.verdict(run.spread([3.9, 4.1, 4.2]), 4.0) == "met"
    # A maximum above the bound does not make it: the median decides.
    assert run.verdict(run.spread([3.0, 3.5, 9.0]), 4.0) == "missed"
    assert run.verdict(run.spread([5.0, 6.0]), 4.0) == "too few repeats"


def test_shared_clock_rate_spans_first_start_to_last_end():
    # Two processes of 100 envs x 50 steps, timed over [10, 12] and [11, 14]: 10,000
    # steps over 4 s, not the 2,500 + 1,667 of adding their own rates.
    each = [
        {"wall_start": 10.0, "wall_end": 12.0},
        {"wall_start": 11.0, "wall_end": 14.0},
    ]
    assert bench_run().shared_clock_rate(each, envs=100, steps=50) == 2_500.0


def test_torcs_startup_cancels_between_two_race_lengths():
    torcs = bench_torcs()
    # A start-up of 3 s, then 1,000 simulated s per wall s: races of 100 and 1,000
    # simulated s take 3.1 s and 4 s; the rate is 1,000 / 0.002 physics steps/s,
    # where the long race alone would read 1,000 / 4 / 0.002.
    rate = torcs.startup_free_rate((3.1, 100.0), (4.0, 1000.0))
    assert rate == pytest.approx(1000.0 / 0.002)
    with pytest.raises(ValueError, match="not longer"):
        torcs.startup_free_rate((4.0, 1000.0), (3.1, 100.0))


def _made_up_repeat(env, torcs, compile_now, compile_ref):
    part = {"trace_lower_s": 1.0, "compile_s": 2.0}
    return {
        "env_standing": {"agent_steps_per_s": env},
        "env_random": {"agent_steps_per_s": env / 2},
        "per_core": {"agent_steps_per_s": 1.5 * env},
        "torcs": {
            "agent_steps_per_s_one_process": torcs / 2,
            "agent_steps_per_s_per_machine": torcs,
        },
        "lidar": {"scans_per_s": 500_000.0},
        "lidar_baseline": {"scans_per_s": 100_000.0},
        "compile": {
            "total_s": compile_now,
            "sum_s": 9.0,
            "init": part,
            "iteration": part,
            "eval": part,
        },
        "compile_reference": {
            "total_s": compile_ref,
            "sum_s": 9.0,
            "init": part,
            "iteration": part,
            "eval": part,
        },
        "e2e": {"env_steps_per_s": 30_000.0},
        "e2e_reference": {"env_steps_per_s": 18_000.0},
    }


def test_targets_from_made_up_repeats():
    run = bench_run()
    reps = [
        _made_up_repeat(200_000.0, 40_000.0, 12.0, 24.0),  # 5.0 x, 2.0 x
        _made_up_repeat(150_000.0, 50_000.0, 10.0, 30.0),  # 3.0 x, 3.0 x
        _made_up_repeat(180_000.0, 40_000.0, 16.0, 24.0),  # 4.5 x, 1.5 x
    ]
    t = run.targets(reps)
    assert (t["env_vs_torcs"]["median"], t["env_vs_torcs"]["verdict"]) == (4.5, "met")
    assert (t["compile"]["min"], t["compile"]["median"]) == (1.5, 2.0)
    assert t["compile"]["verdict"] == "met"
    assert t["end_to_end"]["median"] == pytest.approx(30 / 18)
    assert t["lidar"]["median"] == 5.0
    rows = {r[0]: r[1:] for r in run.repeated_rows(reps)}
    # Per core 1.5 x env over TORCS: 300/40, 225/50, 270/40 = 7.5, 4.5, 6.75.
    assert rows["ours per core / TORCS per machine"] == ["4.50", "6.75", "7.50", "3"]
    assert rows["env agent steps/s, active, 2048 envs, standing starts"][1] == "180,000"


def test_history_keeps_each_run_on_its_own_machine():
    run = bench_run()
    a = {"cpu": "AMD EPYC", "cores": 2, "platform": "Linux-6.18.44-fc-v3296"}
    b = dict(a, platform="Linux-6.1.0-other")
    assert run.same_machine(a, dict(a)) and not run.same_machine(a, b)
    history = [
        {"date": "d1", "commit": "c1", "machine": a, "protocol": 2, "medians": {}},
        {
            "date": "d2",
            "commit": "c2",
            "machine": b,
            "protocol": 2,
            "medians": {"lidar": 5.1},
        },
    ]
    rows = run.history_rows(history)
    assert [r[2] for r in rows] == [
        "AMD EPYC, 2 cores, Linux-6.18.44-fc-v3296",
        "AMD EPYC, 2 cores, Linux-6.1.0-other",
    ]
    assert rows[1][4 + list(run.TARGETS).index("lidar")] == "5.10"
    # One model name, two generations: not the same machine, and the row says so.
    zen5 = dict(a, cpu_id="family 26 model 2 stepping 1, AVX-512")
    assert not run.same_machine(a, zen5)
    (row,) = run.history_rows([dict(history[0], machine=zen5)])
    assert row[2] == (
        "AMD EPYC (family 26 model 2 stepping 1, AVX-512), 2 cores, "
        "Linux-6.18.44-fc-v3296"
    )


def test_network_flops_agree_with_xlas_own_count():
    """A second count of the same work: XLA's cost analysis of the compiled forward
    pass and of the loss's gradient. XLA counts each dot as 2 M N K FLOPs plus one
    FLOP per bias add and per ReLU output (and a few for the log-std concat and
    the value's reshape), so its forward count lies between the analytic dense
    count and that count plus 3 FLOPs per layer output; the gradient costs about
    twice the forward pass more (SB3's and our "3 passes")."""
    import jax
    import jax.numpy as jnp

    from a4wd_jax import config as cfg
    from a4wd_jax.networks import ActorCritic

    n = 64
    for preset in ("paper", "cpu"):
        c = cfg.preset(preset)
        model = ActorCritic(action_size=5, trunk=c.trunk, value_layers=c.value_layers)
        obs = jnp.ones((n, 28))
        params = model.init(jax.random.PRNGKey(0), obs)
        forward = jax.jit(model.apply).lower(params, obs).compile().cost_analysis()
        forward = forward[0] if isinstance(forward, list) else forward

        def loss(p, model=model, obs=obs):
            head, value = model.apply(p, obs)
            return jnp.sum(head**2) + jnp.sum(value**2)

        grad = jax.jit(jax.grad(loss)).lower(params).compile().cost_analysis()
        grad = grad[0] if isinstance(grad, list) else grad
        analytic = bench_measures().network_flops(preset)["forward_flops_per_sample"]
        outputs = sum(c.trunk) + sum(c.value_layers) + 5 + 1
        per_sample = forward["flops"] / n
        assert analytic <= per_sample <= analytic + 3 * outputs, (preset, per_sample)
        # Backward: about two forward passes (weight and input gradients).
        backward = grad["flops"] / n - per_sample
        assert 1.8 * analytic <= backward <= 2.3 * analytic, (preset, backward)


def test_a_protocol_1_results_file_becomes_one_history_line(tmp_path):
    old = {
        "date": "2026-12-18",
        "commit": "67799fc",
        "machine": {"cpu": "AMD EPYC", "cores": 2, "platform": "P1", "load": [1]},
        "table": [
            ["lidar scans/s, 2048 cars", "747,137", "147,138", "5.08"],
            ["ours (2048 envs, one process) / TORCS per machine", "4.94", "", ""],
        ],
    }
    path = tmp_path / "RESULTS.json"
    path.write_text(json.dumps(old))
    (line,) = bench_run().previous_history(path)
    assert line["protocol"] == 1 and line["commit"] == "67799fc"
    assert line["machine"] == {"cpu": "AMD EPYC", "cores": 2, "platform": "P1"}
    assert line["medians"] == {"env_vs_torcs": 4.94, "lidar": 5.08}
    assert bench_run().previous_history(tmp_path / "missing.json") == []


def test_the_readme_quotes_the_latest_protocol_run():
    """The README's throughput lines are one run's: the latest in RESULTS.json, its
    commit and date, and each target's median with its min-max range (as the
    README writes them, two decimals)."""
    results = json.loads((BENCH / "RESULTS.json").read_text())
    readme = (BENCH.parents[1] / "README.md").read_text()
    section = readme.split("### Throughput", 1)[1].split("\n## ", 1)[0]
    text = " ".join(section.split())  # the paragraph's line breaks do not count
    assert results["commit"] in text
    assert results["date"][:10] in text
    for name, target in results["targets"].items():
        median = f"{target['median']:.2f} x"
        spread = f"({target['min']:.2f}-{target['max']:.2f})"
        assert median in text, (name, median)
        assert spread in text, (name, spread)
