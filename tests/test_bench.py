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
