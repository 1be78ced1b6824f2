"""How the machine's CPU time went, from Linux's /proc/stat: to tell a slow run from a robbed one.

On a virtual machine the hypervisor may run other work on this guest's cores for a while
(steal time), and the same code then reaches fewer generations or misses deadlines. How much
is stolen depends on the host and on the run itself: on the 2-core development VM two busy
loops lost 0.0-0.1 % of the CPU time, real-time runs of 10-50 agents, which sleep and wake
thousands of times a second, 0.0-14.4 % on average and up to 32 % in one step. The world reads
these counters at every step, so that a record says, step by step, how much of the machine's
CPU time was stolen and how much was left idle; the benchmarks report the same over their runs.

The counters are in clock ticks (USER_HZ, 100 per second on Linux) summed over all CPUs: a
200 ms step on 2 cores spans 40 ticks, so a step's shares are exact to about 2.5 %. One
process's CPU time (all its threads) comes from /proc/PID/stat, in the same ticks.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from world.runtime.memory import PROC

PROC_STAT = Path("/proc/stat")


@dataclass(frozen=True)
class CpuTimes:
    """Clock ticks since boot, all CPUs: busy (user, nice, system, irq, softirq; guest time is
    inside user and nice), idle (idle, iowait) and stolen (steal: the hypervisor ran something
    else on this guest's cores)."""

    busy: int
    idle: int
    stolen: int


def read_cpu_times(path: Path = PROC_STAT) -> CpuTimes | None:
    """The machine's CPU times now; None where there is no readable /proc/stat (not Linux)."""
    try:
        with path.open() as stat:
            line = stat.readline()
    except (OSError, ValueError):  # ValueError: not text
        return None
    parts = line.split()
    if (
        len(parts) < 9
        or parts[0] != "cpu"
        or not all(p.isascii() and p.isdigit() for p in parts[1:9])
    ):
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = (int(p) for p in parts[1:9])
    return CpuTimes(busy=user + nice + system + irq + softirq, idle=idle + iowait, stolen=steal)


def usable_cores() -> int:
    """The cores this process may run on (its affinity), not the machine's."""
    return len(os.sched_getaffinity(0))


def read_process_cpu_s(pid: int, proc: Path = PROC) -> float | None:
    """Process pid's CPU time so far, user and system, all its threads, in seconds; None when
    it has gone or /proc cannot say."""
    try:
        text = (proc / str(pid) / "stat").read_text()
    except (OSError, ValueError):  # ValueError: not text
        return None
    # The command name, in parentheses, may hold spaces: the fields count from its end.
    fields = text[text.rfind(")") + 2 :].split()
    try:
        user, system = int(fields[11]), int(fields[12])
    except (IndexError, ValueError):
        return None
    return (user + system) / os.sysconf("SC_CLK_TCK")


def cpu_shares(before: CpuTimes | None, after: CpuTimes | None) -> tuple[float, float]:
    """(stolen, idle): the fractions of the CPU time between two readings that the hypervisor
    took and that nothing used; NaN when a reading is missing or no tick passed between them.
    A counter that went back (Linux lets iowait, and on some kernels idle, decrease) counts 0."""
    if before is None or after is None:
        return math.nan, math.nan
    busy = max(0, after.busy - before.busy)
    idle = max(0, after.idle - before.idle)
    stolen = max(0, after.stolen - before.stolen)
    total = busy + idle + stolen
    if total == 0:
        return math.nan, math.nan
    return stolen / total, idle / total


def step_shares_percent(stolen: np.ndarray, idle: np.ndarray) -> dict[str, float] | None:
    """A record's per-step shares (cpu_stolen, cpu_idle) in %: the mean over the measured steps
    of the share stolen (real-time steps last dt, step 0 its lead-in more; lockstep steps
    differ, so there it is a mean per step, not per second), the most stolen in one step and
    the mean idle; None when no step was measured (in-process, off Linux, an older record)."""
    known = np.isfinite(stolen) & np.isfinite(idle)
    if not known.any():
        return None
    return {
        "cpu_stolen_percent": round(100 * float(stolen[known].mean()), 1),
        "cpu_stolen_max_step_percent": round(100 * float(stolen[known].max()), 1),
        "cpu_idle_percent": round(100 * float(idle[known].mean()), 1),
    }


def interval_shares_percent(before: CpuTimes | None, after: CpuTimes | None) -> dict[str, float]:
    """The shares between two readings in %, keyed as step_shares_percent's; empty when they
    cannot be had (so that a JSON report leaves them out rather than writing NaN)."""
    stolen, idle = cpu_shares(before, after)
    if math.isnan(stolen):
        return {}
    return {"cpu_stolen_percent": round(100 * stolen, 1), "cpu_idle_percent": round(100 * idle, 1)}


def describe_shares(shares: dict[str, float] | None) -> str:
    """One line for a person: "4.2 % stolen by the hypervisor (at most 11 % in a step), 21.5 %
    idle", or why there is nothing to say."""
    if not shares:
        return "not measured (no /proc/stat on this machine, or an in-process run)"
    worst = shares.get("cpu_stolen_max_step_percent")
    in_step = "" if worst is None else f" (at most {worst:.0f} % in a step)"
    return (
        f"{shares['cpu_stolen_percent']:.1f} % stolen by the hypervisor{in_step}, "
        f"{shares['cpu_idle_percent']:.1f} % idle"
    )
