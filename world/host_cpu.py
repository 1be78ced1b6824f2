"""How the machine's CPU time went, from Linux's /proc/stat: to tell a slow run from a robbed one.

On a virtual machine the hypervisor may give this guest's cores to others for a while (steal
time). The same run then reaches fewer generations or misses deadlines though nothing in it
changed: on the 2-core development VM, 20 % of the CPU time was stolen during one 14-robot
realtime run, and a few percent while idle. The world samples these counters at every step, so
that a record says, step by step, how much of the machine's CPU time was stolen and how much
was left idle; the benchmarks report the same over their runs.

The counters are in clock ticks (USER_HZ, 100 per second on Linux) summed over all CPUs: a
200 ms step on 2 cores spans 40 ticks, so a step's shares are exact to about 2.5 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PROC_STAT = Path("/proc/stat")


@dataclass(frozen=True)
class CpuTimes:
    """Clock ticks since boot, all CPUs: busy (user, nice, system, irq, softirq), idle (idle,
    iowait) and stolen (steal: the hypervisor ran something else on this guest's cores)."""

    busy: int
    idle: int
    stolen: int


def read_cpu_times(path: Path = PROC_STAT) -> CpuTimes | None:
    """The machine's CPU times now; None where there is no readable /proc/stat (not Linux)."""
    try:
        with path.open() as stat:
            line = stat.readline()
    except OSError:
        return None
    parts = line.split()
    if len(parts) < 9 or parts[0] != "cpu" or not all(p.isdigit() for p in parts[1:9]):
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = (int(p) for p in parts[1:9])
    return CpuTimes(busy=user + nice + system + irq + softirq, idle=idle + iowait, stolen=steal)


def cpu_shares(before: CpuTimes | None, after: CpuTimes | None) -> tuple[float, float]:
    """(stolen, idle): the fractions of the CPU time between two readings that the hypervisor
    took and that nothing used; NaN when a reading is missing or no tick passed between them."""
    if before is None or after is None:
        return math.nan, math.nan
    stolen = after.stolen - before.stolen
    idle = after.idle - before.idle
    total = stolen + idle + after.busy - before.busy
    if total <= 0:
        return math.nan, math.nan
    return stolen / total, idle / total


def step_shares_percent(stolen: np.ndarray, idle: np.ndarray) -> dict[str, float] | None:
    """A record's per-step shares (cpu_stolen, cpu_idle) in %: the mean stolen, the most
    stolen in one step and the mean idle; None when no step has them (in-process, not Linux)."""
    known = np.isfinite(stolen) & np.isfinite(idle)
    if not known.any():
        return None
    return {
        "cpu_stolen_percent": round(100 * float(stolen[known].mean()), 1),
        "cpu_stolen_max_step_percent": round(100 * float(stolen[known].max()), 1),
        "cpu_idle_percent": round(100 * float(idle[known].mean()), 1),
    }
