"""Bad input that once escaped: one line naming the problem and exit code 2, before any work."""

from __future__ import annotations

import re
import threading
from pathlib import Path

import numpy as np
import pytest
from helpers import Processes, finish

from world.model.record import RunRecord
from world.model.scenario_file import default_scenario, scenario_from_dict
from world.runtime.cli import check_writable_folder


def one_error_line(processes: Processes, *argv: str) -> str:
    code, _, stderr = finish(processes.start(*argv), timeout_s=60)
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "error: " in lines[0], stderr
    assert "Traceback" not in stderr
    return lines[0]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--robots", "1000000000"], "--robots: needs 1 to 1000 robots, got 1000000000"),
        (["--startup-timeout", "inf"], "--startup-timeout: must be in (0, 3600] seconds, got inf"),
        (["--startup-timeout", "1e300"], "--startup-timeout: must be in (0, 3600]"),
        (["--lease", "nan"], "--lease: must be in [0.1, 600] seconds, got nan"),
        (["--delay-s", "nan"], "faults.delay_s: must be finite and in [0, 3600] s, got nan"),
        (["--delay-s", "1e12"], "in [0, 3600] s, got 1000000000000.0"),
        (["--margin", "nan"], "--margin: must be in [0, 10)"),
        (["--checkpoint", "nan"], "--checkpoint: must be in [0, 3600] seconds, got nan"),
        (
            ["--mode", "realtime", "--margin", "0.2"],
            "--margin: must be below the control period run.dt_s = 0.2 s, got 0.2",
        ),
        (["--set", "polish=3"], "--set polish=3: give table.key=VALUE"),
        (["--set", "mpc.nash_gap=yes"], "'yes' is not a TOML value"),
        (["--set", "ccpso.polish_iterations=0"], "ccpso.polish_iterations: must be in [1, 1000]"),
        (["--set", "mpc.sqp_exchanges=101"], "mpc.sqp_exchanges: must be in [1, 100]"),
        (["--set", "ccpso.polish=1"], "ccpso.polish: unknown key"),
        (["--set", "mpc.q=[1e308, 0.1, 0.001]"], "mpc.q: must be within ±1e+09, got 1e+308"),
    ],
)
def test_launcher_flags(processes: Processes, args: list[str], message: str) -> None:
    assert message in one_error_line(processes, "-m", "scripts.launch", *args)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["scripts.bench_floor", "--robots", "0"], "--robots: needs 1 to 1000 robots, got 0"),
        (["scripts.bench_floor", "--rounds", "-5"], "--rounds: must be in [1, 10000000], got -5"),
        (["scripts.bench_kernel", "--against", ".", "--pairs", "0"], "--pairs and --inprocess"),
    ],
)
def test_benchmark_flags(processes: Processes, args: list[str], message: str) -> None:
    assert message in one_error_line(processes, "-m", *args)


def test_a_kernel_benchmark_against_a_folder_that_is_no_checkout_measures_nothing(
    processes: Processes, tmp_path: Path
) -> None:
    """It once ran both workers on this tree's modules and reported a ratio of 1."""
    line = one_error_line(processes, "-m", "scripts.bench_kernel", "--against", str(tmp_path))
    assert f"--against: {str(tmp_path)!r} is not a ccmpc checkout" in line
    (tmp_path / "agents" / "mpc").mkdir(parents=True)
    (tmp_path / "agents" / "mpc" / "ccpso.py").touch()
    line = one_error_line(
        processes, "-m", "scripts.bench_kernel", "--against", str(tmp_path), "--pairs", "1"
    )
    assert "--against: the worker in" in line and "cannot import what it measures" in line


def test_an_agent_given_a_cpu_it_may_not_use_says_so(processes: Processes) -> None:
    line = one_error_line(
        processes, "-m", "agents", "--run-id", "r", "--robot", "0", "--cpus", "100000"
    )
    assert "--cpus: CPU 100000 is not one this process may use" in line


def test_a_run_too_big_for_the_memory_is_refused_before_it_starts(
    processes: Processes, tmp_path: Path
) -> None:
    toml = tmp_path / "big.toml"
    toml.write_text("[mpc]\nhorizon_steps = 100000\n[ccpso]\nparticles = 100000\n")
    line = one_error_line(processes, "-m", "scripts.launch", "--scenario", str(toml))
    assert "the run needs about" in line and "of this machine's" in line


def test_a_scenario_over_the_reply_cap_is_refused_at_launch(
    processes: Processes, tmp_path: Path
) -> None:
    points = ", ".join(f"[{t}.0, {0.01 * t}, 0.0]" for t in range(100_000))
    toml = tmp_path / "long.toml"
    toml.write_text(
        f'[run]\nduration_s = 1.0\n[reference]\nkind = "waypoints"\npoints = [{points}]\n'
    )
    line = one_error_line(processes, "-m", "scripts.launch", "--scenario", str(toml))
    assert "over the 1,048,576-byte cap of the world's scenario reply" in line


def test_the_world_refuses_a_folder_as_its_record_before_the_run(
    processes: Processes, tmp_path: Path
) -> None:
    line = one_error_line(processes, "-m", "world", "--run-id", "r", "--out", str(tmp_path))
    assert "is a folder; give the record's file name" in line
    assert not list(tmp_path.iterdir()), "nothing written"


def test_processes_checking_one_folder_at_once_do_not_refuse_each_other(tmp_path: Path) -> None:
    """A world and a viewer check their --out/--save folder together at launch; a shared probe
    file name once let one delete the other's probe, refusing a writable folder."""
    refused: list[str] = []

    def check_often() -> None:
        for _ in range(200):
            try:
                check_writable_folder(tmp_path, "--out")
            except SystemExit:
                refused.append("--out")

    threads = [threading.Thread(target=check_often) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert refused == [] and list(tmp_path.iterdir()) == []


def test_the_world_refuses_an_observer_wait_out_of_range(
    processes: Processes, tmp_path: Path
) -> None:
    out = str(tmp_path / "run.npz")
    line = one_error_line(
        processes, "-m", "world", "--run-id", "r", "--out", out, "--wait-launcher", "-1"
    )
    assert "--wait-launcher: must be in [0, 600] seconds, got -1" in line


def test_corrupt_and_inconsistent_records_are_named(tmp_path: Path) -> None:
    scenario = scenario_from_dict({"run": {"duration_s": 0.4}})
    from agents.inprocess import run_inprocess

    good = tmp_path / "run.npz"
    run_inprocess(scenario).save(good)
    data = dict(np.load(good))
    cases = {
        "one_dim": {**data, "states": data["states"][:, 0, 0]},
        "fewer_robots": {**data, "states": data["states"][:, :2], "inputs": data["inputs"][:, :2]},
        "short_inputs": {**data, "inputs": data["inputs"][:1]},
    }
    for name, arrays in cases.items():
        np.savez(tmp_path / f"{name}.npz", **arrays)
    flipped = bytearray(good.read_bytes())
    flipped[len(flipped) // 2] ^= 0xFF
    (tmp_path / "flipped.npz").write_bytes(bytes(flipped))
    np.save(tmp_path / "bare.npy", data["states"])  # np.load takes it, and returned no archive
    (tmp_path / "bare.npy").rename(tmp_path / "bare.npz")
    (tmp_path / "text.npz").write_text("states")
    (tmp_path / "folder.npz").mkdir()
    expected = {
        "one_dim": "states must be (K + 1, M, 3)",
        "fewer_robots": "its scenario has 5 robots, its states 2",
        "short_inputs": "inputs must be (2, 5, 2)",
        "flipped": "damaged",
        "bare": "not an .npz archive",
        "text": "not an .npz archive",
        "folder": "Is a directory",
        "absent": "No such file",
    }
    for name, message in expected.items():
        with pytest.raises(ValueError, match=re.escape(message)):
            RunRecord.load(tmp_path / f"{name}.npz")
    assert RunRecord.load(good).states.shape == (3, 5, 3)
    assert default_scenario(5).robot_count == 5


def test_viz_names_a_corrupt_record(processes: Processes, tmp_path: Path) -> None:
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 not really a zip")
    line = one_error_line(
        processes,
        "-m",
        "viz",
        "--record",
        str(tmp_path / "bad.npz"),
        "--save",
        str(tmp_path / "x.rrd"),
    )
    assert "--record: cannot read" in line


def test_the_centralised_reference_is_refused_over_zenoh(processes: Processes) -> None:
    line = one_error_line(processes, "-m", "scripts.launch", "--optimizer", "central")
    assert "runs in one process only (--transport inproc)" in line
