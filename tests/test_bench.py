"""The throughput benchmark's analytic parts (its timings are never asserted)."""

import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "experiments" / "bench"


def bench_run():
    spec = importlib.util.spec_from_file_location("bench_run", BENCH / "run.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_network_flops_of_the_paper_preset_by_hand():
    # 28 observations -> 300 -> 600 -> 600 shared, a 5-action head, a 600 value
    # layer and the value output: multiply-adds per sample, 2 FLOPs each.
    macs = 28 * 300 + 300 * 600 + 600 * 600 + 600 * 5 + 600 * 600 + 600 * 1
    flops = bench_run().network_flops("paper")
    assert flops["forward_flops_per_sample"] == 2 * macs == 1_824_000
    # One rollout forward pass, then 10 epochs of forward + backward (3 passes).
    assert flops["flops_per_env_step"] == 2 * macs * (1 + 3 * 10)


def test_network_flops_of_the_cpu_preset_by_hand():
    macs = 28 * 128 + 128 * 128 + 128 * 5 + 128 * 128 + 128 * 1
    flops = bench_run().network_flops("cpu")
    assert flops["flops_per_env_step"] == 2 * macs * (1 + 3 * 4)


def test_table_ratios_from_made_up_measurements():
    # Every ratio of the table worked out by hand from round made-up rates.
    from types import SimpleNamespace

    run = bench_run()
    args = SimpleNamespace(cars=["active"], envs=[64, 2048], at=2048, presets=["paper"])
    today = {
        "env": {
            ("active", 64): {"agent_steps_per_s": 50_000.0},
            ("active", 2048): {"agent_steps_per_s": 120_000.0},
        }
    }
    env_now = dict(today["env"][("active", 2048)], state_bytes_per_env=640.0)
    side = {
        "today": {
            ("env", "active"): env_now,
            ("physics", "active"): {"physics_steps_per_s": 8e6},
            "lidar": {"scans_per_s": 300_000.0},
            "reset": {"resets_per_s": 100_000.0},
        },
        "baseline": {
            ("env", "active"): {"agent_steps_per_s": 40_000.0},
            ("physics", "active"): {"physics_steps_per_s": 4e6},
            "lidar": {"scans_per_s": 100_000.0},
            "reset": {"resets_per_s": 50_000.0},
        },
    }
    flops = run.network_flops("paper")["flops_per_env_step"]
    results = {
        "baseline": "6801fbf",
        "matmul": {"gflops": 200.0, "best_size": 2048},
        "network_flops": {"paper": {"flops_per_env_step": flops}},
        "torcs": {
            "agent_steps_per_s_one_process": 15_000.0,
            "agent_steps_per_s_two_processes": 30_000.0,
        },
        "ours_per_core": {"agent_steps_per_s": 210_000.0},
    }
    train = {
        ("today", "paper", "loop"): {"env_steps_per_s": 2_000.0},
        ("today", "paper", "sb3"): {
            "env_steps_per_s": 500.0,
            "spec": {"envs": 24},
            "torch": "2.x",
            "torch_threads": 2,
            "rollout_s_per_iteration": 20.0,
            "update_s_per_iteration": 78.3,
        },
        ("today", "paper", "loop_sb3_layout"): {"env_steps_per_s": 1_500.0},
    }
    rows = {r[0]: r[1:] for r in run.table(args, today, side, results, train)}
    assert rows["env agent steps/s, active, 2048 envs"] == ["120,000", "40,000", "3.00"]
    assert rows["env agent steps/s, active, 64 envs"] == ["50,000", "-", "-"]
    assert rows["physics steps/s, active, 2048 cars"][2] == "2.00"
    assert rows["lidar scans/s, 2048 cars"][2] == "3.00"
    assert rows["random-start resets/s, 2048 envs (whole batch)"][2] == "2.00"
    sb3 = [k for k in rows if k.startswith("SB3 PPO (torch")]
    assert sb3 and "24 envs" in sb3[0] and "ours at 2048 envs" in sb3[0]
    assert rows[sb3[0]] == ["500", "", "4.00"]
    assert "rollout 20.0, update 78.3" in next(k for k in rows if "per iteration" in k)
    layout = next(k for k in rows if "SB3's layout" in k)
    assert rows[layout] == ["1,500", "", "3.00"]
    # Network work: 2,000 env steps/s x 56.5 MFLOP = 113.1 GFLOP/s, 0.57 of 200.
    paper_gf = next(k for k in rows if k.startswith("paper preset's compiled"))
    assert rows[paper_gf] == [f"{2000 * flops / 1e9:,.1f}", "", "0.57"]
    assert rows["SB3 PPO, network GFLOP/s (x: of the matmul reference)"][2] == "0.14"
    assert rows["ours, one process per core, 2048 envs each"][0] == "210,000"
    assert rows["ours (2048 envs, one process) / TORCS per machine"][0] == "4.00"
    assert rows["ours (one process per core) / TORCS per machine"][0] == "7.00"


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
        analytic = bench_run().network_flops(preset)["forward_flops_per_sample"]
        outputs = sum(c.trunk) + sum(c.value_layers) + 5 + 1
        per_sample = forward["flops"] / n
        assert analytic <= per_sample <= analytic + 3 * outputs, (preset, per_sample)
        # Backward: about two forward passes (weight and input gradients).
        backward = grad["flops"] / n - per_sample
        assert 1.8 * analytic <= backward <= 2.3 * analytic, (preset, backward)
