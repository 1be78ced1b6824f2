"""How much memory a run's processes hold, from Linux's /proc/PID/smaps_rollup.

Resident memory (Rss) counts every page a process maps, those it shares with others included:
an agent forked from the launcher shares the launcher's imports and compiled kernels until it
writes to them. Proportional memory (Pss) splits each shared page among the processes that map
it, so the agents' proportional figures add up to what they hold together. Both are read, not
estimated; where /proc has no smaps_rollup (not Linux) there is no figure.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass
from pathlib import Path

PROC = Path("/proc")


@dataclass(frozen=True)
class Footprint:
    """A process's resident and proportional memory, in KiB."""

    resident_kib: int
    proportional_kib: int


def read_footprint(pid: int, proc: Path = PROC) -> Footprint | None:
    """Process pid's memory now; None when it has gone or /proc cannot say."""
    fields: dict[str, int] = {}
    try:
        with (proc / str(pid) / "smaps_rollup").open() as rollup:
            for line in rollup:
                name, _, rest = line.partition(":")
                if name in ("Rss", "Pss"):
                    fields[name] = int(rest.split()[0])
    except (OSError, ValueError, IndexError):
        return None
    if set(fields) != {"Rss", "Pss"}:
        return None
    return Footprint(fields["Rss"], fields["Pss"])


def describe_footprints(agents: list[Footprint]) -> str | None:
    """One line on the agents' memory: the medians over agents and the proportional total;
    None without a figure."""
    if not agents:
        return None
    resident = statistics.median(a.resident_kib for a in agents) / 1024
    proportional = statistics.median(a.proportional_kib for a in agents) / 1024
    total = sum(a.proportional_kib for a in agents) / 1024**2
    return (
        f"{resident:.0f} MiB resident, {proportional:.0f} MiB proportional per agent (medians "
        f"of {len(agents)}); {total:.2f} GiB proportional in all"
    )
