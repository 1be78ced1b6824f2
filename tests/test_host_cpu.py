"""The machine's CPU shares (stolen, idle) that the world records step by step."""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path

import numpy as np

from agents.inprocess import run_inprocess
from scripts.summary import agents_cpu_lines, host_cpu_lines
from world.model.record import RunRecord
from world.model.scenario_file import default_scenario, with_overrides
from world.runtime.host_cpu import (
    CpuTimes,
    cpu_shares,
    describe_shares,
    interval_shares_percent,
    read_cpu_times,
    read_process_cpu_s,
    step_shares_percent,
)

# The first lines of a real /proc/stat (2 CPUs): user nice system idle iowait irq softirq steal
# guest guest_nice. Guest time is already counted in user and nice.
STAT = """cpu  4038251 1256416 409895 3395961 10654 0 56026 392892 7 3
cpu0 2063776 628608 206508 1649871 7387 0 27396 195592 0 0
cpu1 1974475 627808 203387 1746089 3266 0 28630 197299 0 0
intr 123 4 5
"""


def stat_file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "stat"
    path.write_text(text)
    return path


def test_the_aggregate_line_is_read_by_kind(tmp_path: Path) -> None:
    times = read_cpu_times(stat_file(tmp_path, STAT))
    busy = 4038251 + 1256416 + 409895 + 0 + 56026
    assert times == CpuTimes(busy=busy, idle=3395961 + 10654, stolen=392892)


def test_shares_are_fractions_of_all_the_time_that_passed() -> None:
    before = CpuTimes(busy=100, idle=50, stolen=10)
    after = CpuTimes(busy=130, idle=60, stolen=20)  # 30 busy, 10 idle, 10 stolen
    assert cpu_shares(before, after) == (10 / 50, 10 / 50)


def test_a_counter_that_went_back_counts_zero() -> None:
    before = CpuTimes(busy=100, idle=50, stolen=10)
    after = CpuTimes(busy=140, idle=45, stolen=20)  # idle (its iowait) went back by 5
    assert cpu_shares(before, after) == (10 / 50, 0.0)


def test_no_reading_or_no_tick_between_readings_gives_nan(tmp_path: Path) -> None:
    same = CpuTimes(busy=1, idle=2, stolen=3)
    for before, after in [(None, same), (same, None), (same, same)]:
        assert all(math.isnan(share) for share in cpu_shares(before, after))
    assert read_cpu_times(tmp_path / "absent") is None
    for bad in [
        "",
        "intr 1 2 3\n",
        "cpu 1 2 3\n",
        "cpu 1 2 x 4 5 6 7 8\n",
        "cpu 1 2 ² 4 5 6 7 8\n",
    ]:
        assert read_cpu_times(stat_file(tmp_path, bad)) is None, bad
    (tmp_path / "binary").write_bytes(b"cpu \xff\xfe 1 2 3 4 5 6 7 8\n")
    assert read_cpu_times(tmp_path / "binary") is None


def test_this_machine_is_read_where_it_has_a_proc_stat() -> None:
    if not Path("/proc/stat").exists():
        assert read_cpu_times() is None
        return
    first = read_cpu_times()
    assert first is not None and min(first.busy, first.idle, first.stolen) >= 0


def test_an_interval_without_readings_leaves_its_shares_out() -> None:
    before = CpuTimes(busy=100, idle=50, stolen=10)
    after = CpuTimes(busy=130, idle=60, stolen=20)
    assert interval_shares_percent(before, after) == {
        "cpu_stolen_percent": 20.0,
        "cpu_idle_percent": 20.0,
    }
    assert interval_shares_percent(None, after) == {}
    assert describe_shares(interval_shares_percent(before, after)) == (
        "20.0 % stolen by the hypervisor, 20.0 % idle"
    )


def test_step_shares_skip_unmeasured_steps_and_say_when_there_are_none() -> None:
    stolen = np.array([0.1, np.nan, 0.3])
    idle = np.array([0.2, np.nan, 0.4])
    assert step_shares_percent(stolen, idle) == {
        "cpu_stolen_percent": 20.0,
        "cpu_stolen_max_step_percent": 30.0,
        "cpu_idle_percent": 30.0,
    }
    assert step_shares_percent(np.full(3, np.nan), np.full(3, np.nan)) is None


def test_records_carry_the_shares_and_older_records_load_without_them(tmp_path: Path) -> None:
    record = run_inprocess(with_overrides(default_scenario(3), duration_s=0.4))
    assert np.isnan(record.cpu_stolen).all() and record.cpu_stolen.shape == (2,)
    path = tmp_path / "run.npz"
    record.save(path)
    older = {f.name: getattr(record, f.name) for f in dataclasses.fields(record)}
    del older["cpu_stolen"], older["cpu_idle"]
    np.savez(tmp_path / "older.npz", **older)
    for loaded in (RunRecord.load(path), RunRecord.load(tmp_path / "older.npz")):
        assert loaded.cpu_stolen.shape == loaded.cpu_idle.shape == (2,)
        assert np.isnan(loaded.cpu_stolen).all() and np.isnan(loaded.cpu_idle).all()


def test_the_summary_sets_the_steal_of_steps_that_missed_a_deadline_against_the_others() -> None:
    record = run_inprocess(with_overrides(default_scenario(3), duration_s=0.8))  # 4 steps
    assert host_cpu_lines(record) == [
        "host CPU      not measured (no /proc/stat on this machine, or an in-process run)"
    ]
    met = np.ones((4, 3), dtype=bool)
    robbed = dataclasses.replace(
        record,
        cpu_stolen=np.array([0.02, 0.30, np.nan, 0.04]),
        cpu_idle=np.array([0.10, 0.05, np.nan, 0.15]),
        deadline_met=met,
    )
    assert host_cpu_lines(robbed) == [
        "host CPU      12.0 % stolen by the hypervisor (at most 30 % in a step), 10.0 % idle"
    ]
    met[1, 2] = met[2, 0] = False  # step 2 has no reading: left out of both
    assert host_cpu_lines(dataclasses.replace(robbed, deadline_met=met))[1] == (
        "              1 step with a missed deadline: 30.0 % stolen, the other steps 3.0 %"
    )


def test_a_process_cpu_time_counts_from_the_end_of_its_command_name(tmp_path: Path) -> None:
    """utime and stime are fields 14 and 15 of /proc/PID/stat, counted after the command name,
    which may hold spaces and parentheses."""
    (tmp_path / "7").mkdir()
    fields = "S 1 7 7 0 -1 4194304 10 0 0 0 250 50 0 0 20 0 3 0 100"
    (tmp_path / "7" / "stat").write_text(f"7 (a (b) c) {fields}\n")
    assert read_process_cpu_s(7, tmp_path) == 300 / os.sysconf("SC_CLK_TCK")
    (tmp_path / "8").mkdir()
    (tmp_path / "8" / "stat").write_text("8 (short) S 1\n")
    assert read_process_cpu_s(8, tmp_path) is None
    assert read_process_cpu_s(9, tmp_path) is None  # gone
    busy_until = time.process_time() + 0.05
    while time.process_time() < busy_until:
        pass
    if Path("/proc/self/stat").exists():
        assert read_process_cpu_s(os.getpid()) >= 0.05 - 2 / os.sysconf("SC_CLK_TCK")


def test_the_agents_cpu_line_sets_a_generation_against_what_the_cores_give() -> None:
    scenario = with_overrides(default_scenario(3), duration_s=0.8)  # 4 steps
    record = run_inprocess(scenario)
    generations = int(record.generations[:3].sum())  # steps 0..2
    lines = agents_cpu_lines(scenario, record, 0.75 * generations * 1e-6 * 400, 2, realtime=True)
    cores = len(os.sched_getaffinity(0))
    budget_us = 1e6 * cores * scenario.run.dt_s / (3 * scenario.ccpso.generations)
    assert lines == [
        f"agents' CPU   300 µs per robot-generation, all threads ({cores} cores give "
        f"{budget_us:.0f} µs for all {scenario.ccpso.generations} of 3 robots every 0.2 s)"
    ]
    assert agents_cpu_lines(scenario, record, 0.3 * generations * 1e-3, 2, realtime=False) == [
        "agents' CPU   300 µs per robot-generation, all threads"
    ]
