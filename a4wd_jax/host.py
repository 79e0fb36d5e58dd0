"""The machine a process runs on, as the records of runs and benchmarks name it.

One owner for the facts every measurement carries beside its numbers: the CPU model
(``/proc/cpuinfo``'s ``model name``, else what :mod:`platform` knows) with its family,
model and widest vector instruction set (`cpu_id`), the platform string and the load
average. `experiments/bench/run.py`, `experiments/soak.py` and
`experiments/study.py` record them, so that results of different machines are never
put in one ratio (docs/benchmarks.md). No JAX import: reading the host costs nothing.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")


def cpu_model(cpuinfo: Path = CPUINFO) -> str:
    """The CPU model: the first processor's ``model name`` in ``cpuinfo``, else
    :func:`platform.processor` or :func:`platform.machine` (never empty)."""
    name = _first_cpu(cpuinfo).get("model name")
    return name or platform.processor() or platform.machine() or "unknown CPU"


def _first_cpu(cpuinfo: Path) -> dict:
    """The first processor's ``key: value`` lines of ``cpuinfo`` ({} if unreadable)."""
    out: dict[str, str] = {}
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, sep, value = line.partition(":")
                key = key.strip()
                if not sep:
                    if out:  # the blank line after the first processor
                        break
                    continue
                if key == "processor" and out:
                    break
                out.setdefault(key, value.strip())
    except OSError:
        return {}
    return out


# The widest vector instruction set a CPU flag names, widest first.
_VECTOR_ISA = (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"))


def cpu_id(cpuinfo: Path = CPUINFO) -> str:
    """What tells two CPUs of one model name apart: family, model and stepping and
    the widest vector instruction set, e.g. ``"family 26 model 2 stepping 1,
    AVX-512"`` ("" where ``cpuinfo`` has none of them). Two "AMD EPYC" machines of
    different generations compile different code, and a chaotic lap can differ
    between them (docs/study.md)."""
    info = _first_cpu(cpuinfo)
    parts = [
        f"{label} {info[key]}"
        for key, label in (("cpu family", "family"), ("model", "model"))
        if info.get(key)
    ]
    if info.get("stepping"):
        parts.append(f"stepping {info['stepping']}")
    flags = set(info.get("flags", "").split())
    isa = next((name for flag, name in _VECTOR_ISA if flag in flags), "")
    return ", ".join(x for x in (" ".join(parts), isa) if x)


def cpu_label(record: dict) -> str:
    """A record's CPU as tables print it: ``"AMD EPYC (family 26 ..., AVX-512)"``,
    the model with its `cpu_id` where the record has one (records since
    2026-12-24), else the model alone ("?" if none)."""
    model = record.get("cpu") or "?"
    return f"{model} ({record['cpu_id']})" if record.get("cpu_id") else model


def load_average() -> list[float]:
    """The 1-, 5- and 15-minute load averages, rounded to 0.01 (NaN where the OS
    has none)."""
    if not hasattr(os, "getloadavg"):
        return [float("nan")] * 3
    return [round(x, 2) for x in os.getloadavg()]


def describe() -> dict:
    """CPU model and `cpu_id`, core count and platform string: what names a machine
    in a benchmark's history."""
    return {
        "cpu": cpu_model(),
        "cpu_id": cpu_id(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
    }
