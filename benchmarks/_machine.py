"""What machine a benchmark ran on (for the 'machine' line of every generated table)."""

from __future__ import annotations

import os
import platform


def cpu_and_memory() -> tuple[int, str, float]:
    """(logical CPUs, CPU model name, memory [GiB]) of this machine."""
    try:
        model = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                     if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or "unknown CPU"
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return os.cpu_count() or 0, model, mem
