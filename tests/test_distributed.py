"""The distributed runtime on real processes: loopback only, unique ports, multicast off.

Every run is checked against the in-process loop (computed here, in this process), which is the
independent answer: in lockstep mode the two records must be bit-identical but for wall times.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import fields
from pathlib import Path

import pytest

from agents.inprocess import run_inprocess
from scripts.cli import find_child
from world.model.record import MACHINE_FIELDS, RunRecord
from world.model.scenario import Scenario, load_scenario, with_overrides
from world.runtime.spawn import child_environment

ROOT = Path(__file__).resolve().parents[1]
ENV = child_environment()

SMALL = """
[run]
seed = 7
duration_s = {duration}
[ccpso]
particles = {particles}
generations = {generations}
[robots]
initial = [[-0.5, -1.0, 0.0], [0.0, -1.0, 1.5707963267948966], [0.5, -1.0, 1.5707963267948966]]
leaders = [0]
"""


def scenario_file(
    tmp_path: Path, *, duration: float = 1.0, particles: int = 6, generations: int = 4
) -> Path:
    path = tmp_path / "scenario.toml"
    path.write_text(SMALL.format(duration=duration, particles=particles, generations=generations))
    return path


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start(*argv: str) -> subprocess.Popen[str]:
    """A process of the project in its own process group, output captured."""
    return subprocess.Popen(
        [sys.executable, *argv],
        cwd=ROOT,
        env=ENV,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def finish(proc: subprocess.Popen[str], timeout_s: float = 120) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"{proc.args} did not finish in {timeout_s} s:\n{err[-3000:]}")
    return proc.returncode, out, err


def assert_same_record(
    got: RunRecord, want: RunRecord, *, ignore: frozenset[str] = frozenset()
) -> None:
    """Bit-identical arrays (dtype, shape, bytes) but for wall times and `ignore`."""
    for field in fields(RunRecord):
        name = field.name
        if name in MACHINE_FIELDS | ignore:
            continue
        a, b = getattr(got, name), getattr(want, name)
        if name == "scenario":
            assert a == b
            continue
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), f"{name} differs"


def group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


class Stderr:
    """Reads a process's stderr in the background (the launcher's progress has no newlines)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.text = ""
        self.thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self.thread.start()

    def _read(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stderr is not None
        while chunk := proc.stderr.read(1):
            self.text += chunk

    def steps_done(self) -> int:
        counts = re.findall(r"\] (\d+)/", self.text)
        return int(counts[-1]) if counts else 0

    def wait_steps(self, steps: int, timeout_s: float = 60) -> None:
        deadline = time.perf_counter() + timeout_s
        while self.steps_done() < steps:
            assert time.perf_counter() < deadline, self.text[-2000:]
            time.sleep(0.02)


# ---------------------------------------------------------------------------------------------
# Equivalence


def test_three_robots_over_zenoh_equal_inprocess(tmp_path: Path) -> None:
    toml = scenario_file(tmp_path)
    out = tmp_path / "run.npz"
    port = free_port()
    proc = start(
        "-m",
        "scripts.launch",
        "--scenario",
        str(toml),
        "--out",
        str(out),
        "--listen",
        f"tcp/127.0.0.1:{port}",
    )
    code, stdout, stderr = finish(proc)
    assert code == 0, stderr
    assert "run id" in stdout and "E_T" in stdout
    assert_same_record(RunRecord.load(out), run_inprocess(load_scenario(toml)))


@pytest.mark.slow
def test_paper_scenario_first_10_s_over_zenoh_equals_inprocess(tmp_path: Path) -> None:
    out = tmp_path / "paper.npz"
    proc = start(
        "-m",
        "scripts.launch",
        "--duration",
        "10",
        "--out",
        str(out),
        "--listen",
        f"tcp/127.0.0.1:{free_port()}",
    )
    reference = run_inprocess(with_overrides(Scenario(), duration_s=10.0))  # while it runs
    code, _, stderr = finish(proc, timeout_s=240)
    assert code == 0, stderr
    assert_same_record(RunRecord.load(out), reference)


# ---------------------------------------------------------------------------------------------
# Isolation and the multi-host shape


def test_two_runs_on_one_router_do_not_interfere(tmp_path: Path) -> None:
    toml = scenario_file(tmp_path, duration=1.4)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start("-m", "world.router", "--listen", endpoint)
    try:
        runs = {
            seed: start(
                "-m",
                "scripts.launch",
                "--scenario",
                str(toml),
                "--seed",
                str(seed),
                "--out",
                str(tmp_path / f"run{seed}.npz"),
                "--connect",
                endpoint,
                "--run-id",
                f"iso-{seed}",
            )
            for seed in (1, 2)
        }
        for seed, proc in runs.items():
            code, _, stderr = finish(proc)
            assert code == 0, stderr
            reference = run_inprocess(with_overrides(load_scenario(toml), seed=seed))
            assert_same_record(RunRecord.load(tmp_path / f"run{seed}.npz"), reference)
    finally:
        os.killpg(router.pid, signal.SIGINT)
        code, stdout, _ = finish(router, timeout_s=10)
    assert code == 0 and "router listening" in stdout


def test_world_router_and_client_agents_that_know_only_endpoint_run_id_index(
    tmp_path: Path,
) -> None:
    toml = scenario_file(tmp_path)
    out = tmp_path / "run.npz"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = "multi-host"
    world = start(
        "-m",
        "world",
        "--run-id",
        run_id,
        "--scenario",
        str(toml),
        "--out",
        str(out),
        "--router",
        endpoint,
    )
    agents = [
        start("-m", "agents", "--connect", endpoint, "--run-id", run_id, "--robot", str(j))
        for j in range(3)
    ]
    stranger = start("-m", "agents", "--connect", endpoint, "--run-id", run_id, "--robot", "7")
    code, _, stderr = finish(stranger)
    assert code == 2 and "robots 0..2, got 7" in stderr
    for proc in [*agents, world]:
        code, _, stderr = finish(proc)
        assert code == 0, stderr
    assert_same_record(RunRecord.load(out), run_inprocess(load_scenario(toml)))


# ---------------------------------------------------------------------------------------------
# Bad input on the wire


def test_rogue_publisher_changes_nothing_and_every_message_is_counted(tmp_path: Path) -> None:
    toml = scenario_file(tmp_path, duration=12.0, particles=4, generations=4)  # 60 cheap steps
    scenario = load_scenario(toml)
    resolved = tmp_path / "resolved.json"
    resolved.write_text(scenario.to_json())
    out = tmp_path / "run.npz"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = "rogue-target"
    launcher = start(
        "-m",
        "scripts.launch",
        "--scenario",
        str(toml),
        "--out",
        str(out),
        "--listen",
        endpoint,
        "--run-id",
        run_id,
    )
    rogue = start(
        str(ROOT / "tests" / "rogue_publisher.py"),
        "--peer",
        endpoint,
        "--run-id",
        run_id,
        "--scenario",
        str(resolved),
    )
    code, _, stderr = finish(launcher)
    assert code == 0, stderr
    code, stdout, rogue_err = finish(rogue)
    assert code == 0, rogue_err
    report = json.loads(stdout)
    assert report["sent_by_step"] <= scenario.step_count - 20, "the rogue was too late to judge"

    record = RunRecord.load(out)
    assert_same_record(record, run_inprocess(scenario), ignore=frozenset({"dropped_messages"}))
    expected = 0
    for key, count in report["sent"].items():
        match = re.search(r"/robot/(\d+)/(state|best|input)$", key)
        if match is None:
            continue  # telemetry, scenario, reference: nobody of the run subscribes
        j, kind = int(match.group(1)), match.group(2)
        if j >= scenario.robot_count:
            continue
        listeners = {
            "state": 1 + len(scenario.neighbors[j]),  # the robot and its neighbours
            "best": sum(j in nbrs for nbrs in scenario.neighbors),
            "input": 1,  # the world
        }[kind]
        expected += count * listeners
    assert expected > 100
    assert int(record.dropped_messages) == expected
    assert "dropped a bad payload" in stderr  # logged, once per source


# ---------------------------------------------------------------------------------------------
# Stopping and dying


def test_sigint_to_the_group_stops_every_process_and_leaves_a_complete_record(
    tmp_path: Path,
) -> None:
    toml = scenario_file(tmp_path, duration=40.0, particles=8, generations=10)
    out = tmp_path / "run.npz"
    launcher = start(
        "-m",
        "scripts.launch",
        "--scenario",
        str(toml),
        "--out",
        str(out),
        "--listen",
        f"tcp/127.0.0.1:{free_port()}",
    )
    stderr = Stderr(launcher)
    stderr.wait_steps(3)
    os.killpg(launcher.pid, signal.SIGINT)
    sent = time.perf_counter()
    code = launcher.wait(timeout=10)
    assert time.perf_counter() - sent < 5.0
    assert code == 130, stderr.text[-2000:]
    assert group_gone(launcher.pid)
    record = RunRecord.load(out)
    steps = len(record.inputs)
    scenario = load_scenario(toml)
    assert 3 <= steps < scenario.step_count
    assert f"record of {steps} steps" in stderr.text
    reference = run_inprocess(with_overrides(scenario, duration_s=steps * scenario.run.dt_s))
    assert_same_record(record, reference, ignore=frozenset({"scenario"}))


def test_a_killed_agent_is_named_and_the_launcher_exits_nonzero(tmp_path: Path) -> None:
    toml = scenario_file(tmp_path, duration=40.0, particles=8, generations=10)
    launcher = start(
        "-m",
        "scripts.launch",
        "--scenario",
        str(toml),
        "--out",
        str(tmp_path / "run.npz"),
        "--listen",
        f"tcp/127.0.0.1:{free_port()}",
    )
    stderr = Stderr(launcher)
    stderr.wait_steps(2)
    victim = child_pid(launcher.pid, "--robot\x001\x00")
    os.kill(victim, signal.SIGKILL)
    code = launcher.wait(timeout=15)
    stderr.thread.join(timeout=5)
    assert code == 1
    assert f"agent 1 (pid {victim}) was killed by SIGKILL" in stderr.text
    assert group_gone(launcher.pid)


def child_pid(parent: int, marker: str) -> int:
    """The pid of the child of `parent` whose command line contains `marker`."""
    pid = find_child(parent, marker)
    assert pid is not None, f"no child of {parent} with {marker!r}"
    return pid


# ---------------------------------------------------------------------------------------------
# Bad input on the command line


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["-m", "scripts.launch", "--connect", "nowhere"], "endpoint"),
        (["-m", "scripts.launch", "--listen", "tcp/127.0.0.1:99999"], "endpoint"),
        (["-m", "scripts.launch", "--run-id", "a/b"], "run id"),
        (["-m", "scripts.launch", "--startup-timeout", "0"], "--startup-timeout"),
        (["-m", "scripts.launch", "--mode", "realtime", "--lead-in", "-1"], "--lead-in: must"),
        (["-m", "world", "--run-id", "r", "--mode", "realtime", "--lead-in", "11"], "[0, 10]"),
        (["-m", "scripts.launch", "--lead-in", "0.5"], "--lead-in: only with --mode realtime"),
        (["-m", "world", "--run-id", "r", "--router", "tcp/x"], "endpoint"),
        (["-m", "world", "--run-id", "r", "--scenario", "/no/such.toml"], "cannot read"),
        (["-m", "agents", "--run-id", "r", "--robot", "-1"], "--robot"),
        (["-m", "agents", "--run-id", "r*", "--robot", "0"], "run id"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(argv: list[str], message: str) -> None:
    code, _, stderr = finish(start(*argv), timeout_s=60)
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], stderr
