"""The fixtures the test modules share: a free loopback endpoint, the small 3-robot scenario
file, and the project's processes (the launcher above all), stopped if a test fails midway.

The plain functions behind them are in helpers.py."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import Processes, ScenarioFile, loopback_endpoint, small_toml

# Tests press Ctrl-C (SIGINT to a process group) as a terminal would. A test run started in the
# background of a script inherits SIGINT ignored, and so would every process it starts: Python
# then never raises KeyboardInterrupt, and such a process no longer stops on Ctrl-C.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def endpoint() -> str:
    """`tcp/127.0.0.1:<port>` on a port nothing listens on."""
    return loopback_endpoint()


@pytest.fixture
def scenario_file(tmp_path: Path) -> ScenarioFile:
    """Writes the 3-robot scenario of helpers.small_toml to tmp_path and gives its path; the
    swarm is a cheap one (6 particles, 4 generations) unless the call says otherwise (None:
    the paper's)."""

    def write(
        *,
        duration_s: float = 1.0,
        particles: int | None = 6,
        generations: int | None = 4,
        seed: int = 7,
        tables: str = "",
        name: str = "scenario.toml",
    ) -> Path:
        path = tmp_path / name
        path.write_text(
            small_toml(
                duration_s=duration_s,
                seed=seed,
                particles=particles,
                generations=generations,
                tables=tables,
            )
        )
        return path

    return write


@pytest.fixture
def processes() -> Iterator[Processes]:
    """Starts the project's processes (`processes.launch(...)`, `processes.run_launcher(...)`);
    whatever of them still runs when the test ends is killed with its process group."""
    started = Processes()
    try:
        yield started
    finally:
        started.stop_all()
