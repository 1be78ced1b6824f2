"""Which CPUs a run's agents use: neighbours together on one core, set on every agent thread.

More agents than cores keep every core busy with several agents; one pinned to a core, by our
reading, keeps its caches and most of its wake-ups on that core (docs/decisions.md, "Real-time
agents pinned to cores in blocks of neighbours").
"""

from __future__ import annotations

import contextlib
import os

from world.runtime.codec import WireError

# --pin: "auto" pins a real-time peer mesh's agents, where it paid; not through a router or in
# lockstep, where it did not (docs/decisions.md). "always": any run; "never": the OS places them.
PIN_CHOICES = ("auto", "always", "never")


def pins_agents(pin: str, *, mode: str, peer_mesh: bool) -> bool:
    """Whether a run of `mode` ("lockstep", "realtime") pins its agents under --pin `pin`;
    peer_mesh: the agents link to each other directly, not through a router."""
    return pin == "always" or (pin == "auto" and mode == "realtime" and peer_mesh)


def usable_cpus() -> list[int]:
    """The CPUs this process may run on, in order (all of them where Linux cannot tell)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def agent_cores(robots: int, cpus: list[int]) -> list[int | None]:
    """Robot j's CPU, or None where the OS places it: with at least as many robots as CPUs (and
    two or more), consecutive robots (ring neighbours) in equal blocks, one block per CPU; the
    robots left over float, to even out the blocks' load. Fewer robots than CPUs: all float."""
    if len(cpus) < 2 or robots < len(cpus):
        return [None] * robots
    block = robots // len(cpus)
    return [cpus[j // block] if j < block * len(cpus) else None for j in range(robots)]


def describe_cores(cores: list[int | None]) -> str | None:
    """The summary's words for agent_cores' answer ("agents 0-1 on CPU 0, 2-3 on CPU 1, 4
    anywhere"); None when no agent is pinned."""
    if all(core is None for core in cores):
        return None
    parts, start = [], 0
    for j in range(1, len(cores) + 1):
        if j == len(cores) or cores[j] != cores[start]:
            robots = f"{start}" if j - 1 == start else f"{start}-{j - 1}"
            where = "anywhere" if cores[start] is None else f"on CPU {cores[start]}"
            parts.append(f"{robots} {where}")
            start = j
    return "agents " + ", ".join(parts)


def parse_cpus(text: str, option: str = "--cpus") -> set[int]:
    """A CPU list as taskset writes it ("1", "0,2", "0-3"), each one this process may use;
    WireError naming what is wrong."""
    usable = usable_cpus()
    cpus: set[int] = set()
    outside: list[int] = []
    for part in text.split(","):
        first, dash, last = part.strip().partition("-")
        try:
            low, high = int(first), int(last if dash else first)
        except ValueError:
            raise WireError(f"{option}: {text!r} is not a CPU list such as 0 or 0,2-3") from None
        if low < 0 or high < low:
            raise WireError(f"{option}: {part.strip()!r} is not a CPU or a range of CPUs")
        if high > usable[-1]:  # checked before the range is built: it may be huge
            outside.append(max(low, usable[-1] + 1))
        else:
            cpus.update(range(low, high + 1))
    outside += sorted(cpus - set(usable))
    if outside:
        raise WireError(
            f"{option}: CPU {min(outside)} is not one this process may use "
            f"({', '.join(map(str, usable))})"
        )
    return cpus


def run_on(cpus: set[int]) -> None:
    """Every thread of this process on `cpus` only, and so every thread they start from now on
    (Linux). Those already running count too: numpy's BLAS starts its pool at import."""
    if not hasattr(os, "sched_setaffinity"):
        return
    tasks = os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else ["0"]
    for task in tasks:
        with contextlib.suppress(ProcessLookupError):  # a thread that has ended meanwhile
            os.sched_setaffinity(int(task), cpus)
