"""`host`: the CPU model and load every benchmark and training chunk records."""

from __future__ import annotations

import math
import platform

from a4wd_jax import host


def test_cpu_model_is_the_first_model_name_line(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(
        "processor\t: 0\nvendor_id\t: AuthenticAMD\n"
        "model name\t: AMD EPYC 7B13 64-Core Processor\n"
        "processor\t: 1\nmodel name\t: Another CPU\n"
    )
    assert host.cpu_model(info) == "AMD EPYC 7B13 64-Core Processor"


def test_cpu_model_without_cpuinfo_falls_back_to_platform(tmp_path):
    expected = platform.processor() or platform.machine() or "unknown CPU"
    assert host.cpu_model(tmp_path / "missing") == expected
    no_name = tmp_path / "cpuinfo"
    no_name.write_text("processor\t: 0\nmodel name\t:   \nflags\t: fpu sse\n")
    assert host.cpu_model(no_name) == expected  # an empty model name is no name


def test_load_average_has_three_rounded_values():
    load = host.load_average()
    assert len(load) == 3
    assert all(math.isnan(x) or (x >= 0 and round(x, 2) == x) for x in load)


def test_describe_names_cpu_cores_and_platform():
    info = host.describe()
    assert set(info) == {"cpu", "cores", "platform"}
    assert info["cpu"] == host.cpu_model() and info["platform"] == platform.platform()
