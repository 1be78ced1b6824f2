"""A run's options, decided once and served to every agent with the scenario.

The launcher, or whoever starts the world by hand, gives them to the world on its command line
(`add_run_option_arguments`, the one definition of these flags and their defaults); the world
serves them with the scenario, so an agent needs only the endpoint, the run id and its index.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from world.runtime.codec import WireError
from world.runtime.wire import MAX_LEAD_IN_S

MODES = ("lockstep", "realtime")
# Realtime: the report must be at the world before its tick; this covers finishing the step,
# encoding and sending the report, and scheduling noise on a loaded machine.
DEFAULT_MARGIN_S = 0.03
# A round waits this long for a neighbour's best (realtime, or lockstep with faults).
DEFAULT_ROUND_BUDGET_S = 0.01
# Realtime: a round goes on without waiting while each neighbour's newest best of the step is
# at most this many generations older than the round's (bounded staleness: exact rounds make
# every agent sleep and wake once per generation; docs/decisions.md, "Real-time rounds").
DEFAULT_MAX_LAG = 12
# ...and at most this many in the last ccpso.polish_generations of the L: their polish is the
# game's Jacobi rounds, which settle only on fresh bests (docs/decisions.md, "A loose lag while
# the swarm searches").
POLISH_MAX_LAG = 3


@dataclass(frozen=True)
class RunOptions:
    """How a run keeps time.

    mode: "lockstep" (the world applies a step when every live robot has reported; agents run
    all L generations in rounds that wait) or "realtime" (the world ticks every dt; agents
    stop margin_s before the tick); lead_in_s: realtime, how long before step 0's tick its
    states go out (None: two periods); round_budget_s: the longest a round waits for a
    neighbour's best (None: DEFAULT_ROUND_BUDGET_S in realtime or with faults, else while the
    neighbour is alive); max_lag: realtime, how many generations a neighbour's newest best may
    lag before a round waits for it (None: DEFAULT_MAX_LAG; in the polished last generations
    at most POLISH_MAX_LAG); refine: realtime, agents go on
    refining after their report until just before the tick.
    """

    mode: str = "lockstep"
    lead_in_s: float | None = None
    margin_s: float = DEFAULT_MARGIN_S
    round_budget_s: float | None = None
    max_lag: int | None = None
    refine: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise WireError(f"--mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        check_seconds("--margin", self.margin_s, 0, 10, upper_open=True)
        if self.round_budget_s is not None:
            check_seconds("--round-budget", self.round_budget_s, 0, 60)
        if self.lead_in_s is not None:
            if self.mode != "realtime":
                raise WireError("--lead-in: only with --mode realtime (lockstep has no ticks)")
            check_seconds("--lead-in", self.lead_in_s, 0, MAX_LEAD_IN_S)
        if self.max_lag is not None:
            if self.mode != "realtime":
                raise WireError(
                    "--max-lag: only with --mode realtime (lockstep rounds wait for the same "
                    "generation's bests, so that runs are reproducible)"
                )
            if type(self.max_lag) is not int or not 0 <= self.max_lag <= 1000:
                raise WireError(f"--max-lag: must be in [0, 1000] generations, got {self.max_lag}")
        if type(self.refine) is not bool:
            raise WireError(f"refine: must be true or false, got {self.refine!r}")

    def check_period(self, dt_s: float) -> None:
        """WireError unless a real-time margin leaves part of the control period dt_s: with
        margin >= dt every deadline would fall before its step's states go out."""
        if self.mode == "realtime" and self.margin_s >= dt_s:
            raise WireError(
                f"--margin: must be below the control period run.dt_s = {dt_s:g} s, "
                f"got {self.margin_s:g}"
            )

    def to_wire(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_wire(cls, value: Any) -> RunOptions:
        """The options of a scenario reply; WireError names what is wrong."""
        names = {f.name for f in dataclasses.fields(cls)}
        if type(value) is not dict or value.keys() != names:
            raise WireError(f"options: must be a map of {sorted(names)}")
        floats = ("lead_in_s", "margin_s", "round_budget_s")
        for name in floats:
            if value[name] is not None and type(value[name]) is not float:
                raise WireError(f"options.{name}: must be a float, got {value[name]!r}")
        return cls(**value)

    def world_argv(self) -> list[str]:
        """These options as `python -m world` flags."""
        argv = ["--mode", self.mode]
        if self.lead_in_s is not None:
            argv += ["--lead-in", repr(self.lead_in_s)]
        if self.margin_s != DEFAULT_MARGIN_S:
            argv += ["--margin", repr(self.margin_s)]
        if self.round_budget_s is not None:
            argv += ["--round-budget", repr(self.round_budget_s)]
        if self.max_lag is not None:
            argv += ["--max-lag", str(self.max_lag)]
        if not self.refine:
            argv.append("--no-refine")
        return argv


def check_seconds(
    flag: str,
    value: float,
    low: float,
    high: float,
    *,
    lower_open: bool = False,
    upper_open: bool = False,
) -> float:
    """value, if a finite number of seconds in the interval; else WireError naming `flag`."""
    inside = isinstance(value, float | int) and math.isfinite(value)  # a number, then compared
    inside = inside and (low < value if lower_open else low <= value)
    inside = inside and (value < high if upper_open else value <= high)
    if not inside:
        interval = f"{'(' if lower_open else '['}{low:g}, {high:g}{')' if upper_open else ']'}"
        raise WireError(f"{flag}: must be in {interval} seconds, got {value}")
    return value


def add_run_option_arguments(parser: argparse.ArgumentParser | Any) -> None:
    """The run's timing flags, for the launcher and `python -m world` alike."""
    parser.add_argument(
        "--mode",
        choices=MODES,
        default=RunOptions.mode,
        help="lockstep: a step when every live robot has reported (deterministic); realtime: "
        "the world ticks every dt, agents stop at the deadline (default: %(default)s)",
    )
    parser.add_argument(
        "--lead-in",
        type=float,
        metavar="SECONDS",
        help="realtime: step 0's states go out this long before its tick, while the robots "
        f"stand still (default: two control periods; at most {MAX_LEAD_IN_S:g})",
    )
    parser.add_argument(
        "--margin",
        type=float,
        default=DEFAULT_MARGIN_S,
        metavar="SECONDS",
        help="realtime: agents stop this long before the next tick, less than run.dt_s "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--round-budget",
        type=float,
        metavar="SECONDS",
        help=f"longest wait for a neighbour's best in a round (default: {DEFAULT_ROUND_BUDGET_S}"
        " in realtime or with faults, else while the neighbour is alive)",
    )
    parser.add_argument(
        "--max-lag",
        type=int,
        metavar="GENERATIONS",
        help="realtime: a round waits only for a neighbour whose newest best of the step is "
        "more than this many generations behind, in the polished last ones at most "
        f"{POLISH_MAX_LAG} (default: {DEFAULT_MAX_LAG} for CCPSO, 0 for SQP and the exact "
        "responses, whose few exchanges are whole solves)",
    )
    parser.add_argument(
        "--no-refine",
        action="store_true",
        help="realtime: agents end each step at their report (default: they go on refining "
        "until just before the tick)",
    )


def run_options_from_args(args: argparse.Namespace) -> RunOptions:
    """The options the flags of add_run_option_arguments give; WireError for bad values."""
    return RunOptions(
        mode=args.mode,
        lead_in_s=args.lead_in,
        margin_s=args.margin,
        round_budget_s=args.round_budget,
        max_lag=args.max_lag,
        refine=not args.no_refine,
    )
