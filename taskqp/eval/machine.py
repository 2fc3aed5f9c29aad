"""The machine a comparison or a benchmark runs on: its description and CPU pinning."""

from __future__ import annotations

import os
import platform
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["cpu_affinity", "machine_description", "pin_to_cores"]

_DISTRIBUTIONS = ("numpy", "scipy", "pin", "coal", "proxsuite", "qpsolvers", "daqp", "pin-pink",
                  "mink", "mujoco", "matplotlib", "taskqp")


def cpu_affinity() -> list[int] | None:
    """The CPUs this process may run on (None where the OS does not say: not Linux)."""
    if sys.platform == "linux":
        return sorted(os.sched_getaffinity(0))
    return None


def pin_to_cores(cores: set[int]) -> bool:
    """Restrict this process to ``cores`` (Linux); False where the OS cannot."""
    if sys.platform == "linux":
        os.sched_setaffinity(0, cores)
        return True
    return False


def machine_description() -> dict[str, Any]:
    """CPU model, cores, OS and the versions of the numerical packages."""
    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:  # no /proc (not Linux): platform.processor() it is
        pass
    versions: dict[str, str | None] = {}
    for dist in _DISTRIBUTIONS:
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    try:
        load: list[float] | None = list(os.getloadavg())
    except OSError:  # the load average is unobtainable
        load = None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "affinity": cpu_affinity(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
        "loadavg": load,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }
