"""The floor benchmark's processes and the round trace: they run, and tracing changes nothing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import ScenarioFile, assert_same_record, loopback_endpoint

from agents.inprocess import run_inprocess
from agents.runtime.trace import TRACE_ENV
from scripts.bench_distributed import bench_distributed, exchange_rounds
from scripts.bench_floor import decompose, floor
from world.model.record import RunRecord
from world.model.scenario_file import load_scenario
from world.runtime.spawn import child_environment


def test_a_traced_lockstep_run_equals_inprocess_and_every_round_is_traced(
    tmp_path: Path, scenario_file: ScenarioFile
) -> None:
    toml = scenario_file(duration_s=1.0)
    out = tmp_path / "run.npz"
    done = subprocess.run(
        [
            *(sys.executable, "-m", "scripts.launch", "--scenario", str(toml)),
            *("--out", str(out), "--no-save", "--listen", loopback_endpoint()),
        ],
        env=child_environment(**{TRACE_ENV: str(tmp_path)}),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    scenario = load_scenario(toml)
    assert_same_record(RunRecord.load(out), run_inprocess(scenario))
    parts = decompose(tmp_path, scenario.robot_count)
    assert parts["rounds_per_agent"] == exchange_rounds(scenario)
    assert all(np.isfinite(value) for value in parts.values())


def test_the_floor_of_three_processes_runs() -> None:
    result = floor(3, 20)
    assert result["round_ms"] > 0


def test_the_lockstep_benchmark_reports_the_floors_bound_beside_the_run() -> None:
    result = bench_distributed(duration_s=0.4, floor_rounds=20)
    rounds = result["steps"] * (result["generations"] + 1)
    assert result["floor_s"] == result["floor_round_ms"] * rounds / 1e3
    assert result["bound_s"] == result["floor_s"] + result["inprocess_wall_s"] / result["cores"]
    assert result["ratio_distributed_to_bound"] * result["bound_s"] == pytest.approx(
        result["distributed_wall_s"]
    )
