"""The machine a benchmark ran on, for the footer of its table.

Ratios against Embree depend on the CPU as much as on our code: the same commit measured
closest 0.65 / any hit 0.64 (geometric means) on a 2-core Intel Xeon VM and 0.48 / 0.43
on a 2-core AMD EPYC (Zen 5) one (README traversal section), because Embree's packet
kernels and our per-lane gathers scale differently between the two. So every benchmark
table says which CPU produced it.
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


def describe() -> str:
    """One line: CPU model and core count, e.g. ``cpu: AMD EPYC, 2 cores``."""
    return f"cpu: {cpu_name()}, {os.cpu_count()} cores"
