"""The agents' memory as the launcher reads it from /proc."""

from __future__ import annotations

import os
from pathlib import Path

from world.runtime.memory import Footprint, describe_footprints, read_footprint


def test_a_footprint_is_read_from_smaps_rollup_and_a_missing_process_has_none(
    tmp_path: Path,
) -> None:
    (tmp_path / "7").mkdir()
    (tmp_path / "7" / "smaps_rollup").write_text(
        "55d0-7ffe ---p 00000000 00:00 0  [rollup]\nRss:  120000 kB\nPss:   40000 kB\n"
        "Pss_Anon:  30000 kB\n"
    )
    assert read_footprint(7, tmp_path) == Footprint(120000, 40000)
    assert read_footprint(8, tmp_path) is None
    (tmp_path / "9").mkdir()
    (tmp_path / "9" / "smaps_rollup").write_text("Rss: many kB\nPss: 1 kB\n")
    assert read_footprint(9, tmp_path) is None


def test_this_process_holds_memory_and_its_share_is_at_most_its_resident_set() -> None:
    here = read_footprint(os.getpid())
    assert here is not None and 0 < here.proportional_kib <= here.resident_kib


def test_the_line_gives_medians_over_agents_and_the_proportional_total() -> None:
    agents = [Footprint(100 * 1024, 40 * 1024), Footprint(120 * 1024, 38 * 1024)]
    assert describe_footprints(agents) == (
        "110 MiB resident, 39 MiB proportional per agent (medians of 2); "
        "0.08 GiB proportional in all"
    )
    assert describe_footprints([]) is None
