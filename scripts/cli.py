"""Command-line plumbing shared by the scripts: scenario options, clean errors, a progress bar."""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path
from typing import TextIO

from world.model.scenario import OPTIMIZERS, Scenario, ScenarioError
from world.model.scenario_file import default_scenario, load_scenario, with_overrides
from world.runtime.cli import fail

# Optimizers that need an optional extra: the module, and the install that brings it.
NEEDS_EXTRA = {
    name: ("casadi", "pip install -e '.[optimum]'")
    for name in ("central", "central-free", "exact", "exact-1")
}


def find_child(parent: int, marker: str) -> int | None:
    """The pid of a child process of `parent` whose command line contains `marker` (e.g.
    "--robot\x001\x00"; a NUL matches a space too, as in a forked agent's), or None."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_text()
        except OSError:
            continue
        words = cmdline.replace("\x00", " ").rstrip(" ") + " "
        wanted = marker.replace("\x00", " ")
        if int(stat.rsplit(")", 1)[1].split()[1]) == parent and wanted in words:
            return int(entry.name)
    return None


def check_duration(duration_s: float, option: str = "--duration") -> None:
    """Fail (exit 2) unless the paper's scenario can run for duration_s (> 0, whole steps)."""
    try:
        with_overrides(default_scenario(), duration_s=duration_s)
    except ScenarioError as exc:
        fail(f"{option}: {exc}")


def add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("scenario")
    group.add_argument("--scenario", type=Path, help="TOML scenario file (default: the paper's)")
    group.add_argument(
        "--robots", type=int, help="no file: a default N-robot scenario (polygon, ring graph)"
    )
    group.add_argument("--seed", type=int, help="override run.seed")
    group.add_argument("--duration", type=float, help="override run.duration_s (seconds)")
    group.add_argument("--no-repair", action="store_true", help="override ccpso.repair = false")
    group.add_argument(
        "--no-polish",
        action="store_true",
        help="the paper's CCPSO as published: override ccpso.polish_generations = 0",
    )
    group.add_argument("--optimizer", choices=OPTIMIZERS, help="override mpc.optimizer")
    group.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="TABLE.KEY=VALUE",
        help="override any scenario key, VALUE in TOML (e.g. --set mpc.nash_gap=true); repeatable",
    )


def check_optimizer_installed(optimizer: str) -> None:
    """Fail (exit 2) if the optimizer's optional extra is not installed."""
    if optimizer in NEEDS_EXTRA:
        module, install = NEEDS_EXTRA[optimizer]
        if importlib.util.find_spec(module) is None:
            fail(f'mpc.optimizer: "{optimizer}" needs {module}, which is not installed: {install}')


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario the options describe; a bad one exits with code 2 and a one-line message."""
    try:
        if args.scenario is not None and args.robots is not None:
            raise ScenarioError("--scenario and --robots: give one or the other, not both")
        if args.scenario is not None:
            scenario = load_scenario(args.scenario)
        else:
            scenario = default_scenario(5 if args.robots is None else args.robots)
        scenario = with_overrides(
            scenario,
            seed=args.seed,
            duration_s=args.duration,
            repair=False if args.no_repair else None,
            optimizer=args.optimizer,
            settings=[*(["ccpso.polish_generations=0"] if args.no_polish else []), *args.set],
        )
    except ScenarioError as exc:
        fail(str(exc))
    check_optimizer_installed(scenario.mpc.optimizer)
    return scenario


class ProgressBar:
    """A one-line progress bar on stderr, redrawn at most 10 times a second."""

    def __init__(self, total: int, label: str, stream: TextIO = sys.stderr) -> None:
        self.total = max(1, total)
        self.label = label
        self.stream = stream
        self.start = time.perf_counter()
        self.last_draw = 0.0
        self.enabled = stream.isatty() or "pytest" not in sys.modules

    def update(self, done: int, extra: str = "") -> None:
        now = time.perf_counter()
        if not self.enabled or (now - self.last_draw < 0.1 and done < self.total):
            return
        self.last_draw = now
        width = 30
        filled = int(width * done / self.total)
        elapsed = now - self.start
        self.stream.write(
            f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{self.total}"
            f" {elapsed:6.1f}s {extra}"
        )
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
