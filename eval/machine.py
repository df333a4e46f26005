"""The machine a benchmark or an evaluation ran on: the footer of the benchmark tables
and the ``machine`` record of ``trbvh eval``'s results.json.

Ratios against Embree depend on the CPU as much as on our code (the same commit,
docs/traversal-history.md: Intel Xeon VM against AMD EPYC VM), so every table says which CPU
produced it.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")


def cpu_name(cpuinfo: Path = CPUINFO) -> str:
    """The CPU's model name (Linux: ``/proc/cpuinfo``; elsewhere ``platform``)."""
    try:
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, sep, val = line.partition(":")
            if sep and key.strip() == "model name" and val.strip():
                return val.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def record() -> dict:
    """The machine as results.json keeps it (``trbvh eval``)."""
    return {
        "platform": platform.platform(),
        "cpu": cpu_name(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }


def describe() -> str:
    """One line: CPU model and core count, e.g. ``cpu: AMD EPYC, 2 cores``."""
    return f"cpu: {cpu_name()}, {os.cpu_count()} cores"
