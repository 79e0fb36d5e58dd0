"""The machine a process runs on, as the records of runs and benchmarks name it.

One owner for the facts every measurement carries beside its numbers: the CPU model
(``/proc/cpuinfo``'s ``model name``, else what :mod:`platform` knows), the platform
string and the load average. `experiments/bench/run.py`, `experiments/soak.py` and
`experiments/study.py` record them, so that results of different machines are never
put in one ratio (docs/benchmarks.md). No JAX import: reading the host costs nothing.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")


def cpu_model(cpuinfo: Path = CPUINFO) -> str:
    """The CPU model: the first ``model name`` line of ``cpuinfo``, else
    :func:`platform.processor` or :func:`platform.machine` (never empty)."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, sep, value = line.partition(":")
                if sep and key.strip() == "model name" and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def load_average() -> list[float]:
    """The 1-, 5- and 15-minute load averages, rounded to 0.01 (NaN where the OS
    has none)."""
    if not hasattr(os, "getloadavg"):
        return [float("nan")] * 3
    return [round(x, 2) for x in os.getloadavg()]


def describe() -> dict:
    """CPU model, core count and platform string: what names a machine in a
    benchmark's history."""
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
    }
