"""How an agent keeps time: its options and their defaults, defined once."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from world.model.scenario import Scenario

# Realtime: the report must be at the world before its tick; this covers finishing the step,
# encoding and sending the report, and scheduling noise on a loaded machine.
DEFAULT_MARGIN_S = 0.03
# A round waits this long for a neighbour's best (realtime, or lockstep with faults).
DEFAULT_ROUND_BUDGET_S = 0.01
# Realtime: a round goes on without waiting while each neighbour's newest best of the step is
# at most this many generations older than the round's (bounded staleness: exact rounds make
# every agent sleep and wake once per generation; docs/decisions.md, "Real-time rounds").
DEFAULT_MAX_LAG = 3


@dataclass(frozen=True)
class AgentOptions:
    """How an agent keeps time.

    mode: "lockstep" (full L generations, rounds wait for every live roster neighbour) or
    "realtime" (stop before deadline = the step's tick + dt - margin_s);
    round_budget_s: the longest a round waits for a neighbour's best before it uses the
    latest it has (None: wait while the neighbour is alive; lockstep without faults only);
    max_lag: realtime, a round of number l waits only for neighbours whose newest best of the
    step is older than l - max_lag, and uses each one's newest (None: DEFAULT_MAX_LAG in
    realtime; lockstep rounds always wait for number l itself, so runs are reproducible);
    world_grace_s: how long the world's token may be gone (a link lost and coming back)
    before this agent gives up; rejoin: a restarted agent, whose neighbours may be dead;
    refine: realtime CCPSO, after the report at the safe stop go on with the step's
    generations while the tick is ahead, without waiting in rounds, and send a final report
    that replaces the first if it is in by the tick.
    """

    mode: str = "lockstep"
    margin_s: float = DEFAULT_MARGIN_S
    round_budget_s: float | None = None
    max_lag: int | None = None
    world_grace_s: float = 3.0
    rejoin: bool = False
    refine: bool = True


def resolved(options: AgentOptions, scenario: Scenario) -> AgentOptions:
    """The options with their mode's defaults filled in: a round budget in realtime or with
    faults, and the bounded staleness of realtime."""
    faults = scenario.faults.drop_best_fraction + scenario.faults.delay_best_fraction > 0
    if options.round_budget_s is None and (options.mode == "realtime" or faults):
        options = dataclasses.replace(options, round_budget_s=DEFAULT_ROUND_BUDGET_S)
    if options.max_lag is None and options.mode == "realtime":
        options = dataclasses.replace(options, max_lag=DEFAULT_MAX_LAG)
    return options
