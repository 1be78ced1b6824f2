"""What the test modules share: loopback ports, the small scenarios, project processes, records.

Plain functions and classes; conftest.py hands the ones a test names to it as fixtures. Test
modules import these as `from helpers import ...` (pytest puts tests/ on the path); a child
interpreter started in the checkout imports `tests.helpers`.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from scripts.cli import find_child
from world.model.record import MACHINE_FIELDS, RunRecord
from world.model.scenario import Scenario
from world.model.scenario_file import default_scenario, scenario_from_dict
from world.runtime.spawn import child_environment

ROOT = Path(__file__).resolve().parents[1]
ENV = child_environment()

# What the scenario_file fixture gives: write(duration_s=..., particles=..., ...) -> the path.
ScenarioFile = Callable[..., Path]

# ---------------------------------------------------------------------------------------------
# Ports


def free_port() -> int:
    """A loopback TCP port that nothing listens on now (the kernel's pick)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def loopback_endpoint() -> str:
    """A Zenoh endpoint on a free loopback port."""
    return f"tcp/127.0.0.1:{free_port()}"


# ---------------------------------------------------------------------------------------------
# Small scenarios

# Three robots 0.5 m apart on a line, robot 0 heading along it and the others up; robot 0 leads.
THREE_ROBOTS = """\
[robots]
initial = [[-0.5, -1.0, 0.0], [0.0, -1.0, 1.5707963267948966], [0.5, -1.0, 1.5707963267948966]]
leaders = [0]
"""


def small_toml(
    *,
    duration_s: float,
    seed: int = 7,
    particles: int | None = None,
    generations: int | None = None,
    tables: str = "",
) -> str:
    """The text of the process tests' 3-robot scenario file: the paper's swarm where particles
    and generations are None, and `tables` (more TOML tables) at the end."""
    swarm = {"particles": particles, "generations": generations}
    ccpso = "".join(f"{key} = {value}\n" for key, value in swarm.items() if value is not None)
    text = f"[run]\nseed = {seed}\nduration_s = {float(duration_s)!r}\n"
    if ccpso:
        text += "[ccpso]\n" + ccpso
    return text + THREE_ROBOTS + tables


def small_scenario(robots: int = 3, duration_s: float = 2.0, **ccpso: object) -> Scenario:
    """default_scenario(robots) for duration_s with 12 particles and 15 generations, unless
    `ccpso` says otherwise."""
    data = default_scenario(robots).to_dict()
    data["run"]["duration_s"] = duration_s
    data["ccpso"].update({"particles": 12, "generations": 15, **ccpso})
    return scenario_from_dict(data)


# ---------------------------------------------------------------------------------------------
# Records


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


def assert_complete(record: RunRecord, steps: int) -> None:
    """No corrupt record: every step there, every state finite, and (on Linux) every step's
    CPU shares measured, the last one too when the run was stopped after it."""
    assert len(record.inputs) == steps
    assert np.isfinite(record.states).all() and np.isfinite(record.error).all()
    if Path("/proc/stat").exists():
        shares = np.stack([record.cpu_stolen, record.cpu_idle])
        assert ((shares >= 0) & (shares <= 1)).all(), shares
        assert (shares.sum(axis=0) <= 1 + 1e-12).all()


# ---------------------------------------------------------------------------------------------
# Processes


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
    """(exit code, stdout, stderr) of a process that must end within timeout_s."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"{proc.args} did not finish in {timeout_s} s:\n{err[-3000:]}")
    return proc.returncode, out, err


def group_gone(pgid: int) -> bool:
    """Whether no process of the process group `pgid` is left."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


def child_pid(parent: int, marker: str) -> int:
    """The pid of the child of `parent` whose command line contains `marker`."""
    pid = find_child(parent, marker)
    assert pid is not None, f"no child of {parent} with {marker!r}"
    return pid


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


# The lease of the realtime launches: how long a silent process stays in the run.
LEASE_S = 1.0


class Processes:
    """The project processes one test starts, each in its own process group; a group still
    there when the test ends (it failed midway) is killed, so it cannot load the next test."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen[str]] = []

    def start(self, *argv: str) -> subprocess.Popen[str]:
        """`python *argv` in the checkout (see `start`)."""
        self.started.append(start(*argv))
        return self.started[-1]

    def launch(self, *args: str, listen: bool = True) -> subprocess.Popen[str]:
        """`python -m scripts.launch *args`, listening on a free loopback port unless told not
        to (for runs that give their own network flags, or none)."""
        network = ("--listen", loopback_endpoint()) if listen else ()
        return self.start("-m", "scripts.launch", *args, *network)

    def run_launcher(
        self, *args: str, listen: bool = True, timeout_s: float = 120
    ) -> tuple[int, str, str]:
        """(exit code, stdout, stderr) of a launch that must end within timeout_s."""
        return finish(self.launch(*args, listen=listen), timeout_s)

    def launch_realtime(self, out: Path, *args: str) -> tuple[subprocess.Popen[str], Stderr]:
        """A realtime launch with a lease of LEASE_S, its record to `out`; its stderr read as
        it comes."""
        realtime = ("--mode", "realtime", "--lease", f"{LEASE_S:g}")
        proc = self.launch(*realtime, "--out", str(out), *args)
        return proc, Stderr(proc)

    def run_realtime(self, out: Path, *args: str, timeout_s: float) -> RunRecord:
        """A realtime launch that must exit 0 and leave no process behind; its record."""
        proc, stderr = self.launch_realtime(out, *args)
        code = proc.wait(timeout=timeout_s)
        stderr.thread.join(timeout=5)
        assert code == 0, stderr.text[-3000:]
        assert group_gone(proc.pid)
        return RunRecord.load(out)

    def stop_all(self) -> None:
        for proc in self.started:
            if proc.poll() is None or not group_gone(proc.pid):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
