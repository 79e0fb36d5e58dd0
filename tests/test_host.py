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
    assert set(info) == {"cpu", "cpu_id", "cores", "platform"}
    assert info["cpu"] == host.cpu_model() and info["platform"] == platform.platform()
    assert info["cpu_id"] == host.cpu_id()


_ZEN5 = (
    "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n"
    "model name\t: AMD EPYC\nstepping\t: 1\n"
    "flags\t\t: fpu sse4_2 avx fma avx2 bmi2 avx512f avx512dq\n\n"
    "processor\t: 1\ncpu family\t: 23\nmodel\t\t: 49\nflags\t\t: avx\n"
)


def test_cpu_id_names_family_model_stepping_and_the_widest_vector_isa(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(_ZEN5)  # the first processor's lines only
    assert host.cpu_id(info) == "family 26 model 2 stepping 1, AVX-512"
    # An AVX2 machine of the same model name reads as another machine.
    info.write_text(_ZEN5.replace(" avx512f avx512dq", "").split("\n\n")[0])
    assert host.cpu_id(info) == "family 26 model 2 stepping 1, AVX2"
    info.write_text("processor\t: 0\nflags\t: fpu sse4_2\n")
    assert host.cpu_id(info) == ""  # nothing to name
    assert host.cpu_id(tmp_path / "missing") == ""
