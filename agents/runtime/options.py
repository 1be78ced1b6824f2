"""How an agent keeps time: the run's options (served by the world) resolved for its mode."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from world.model.scenario import Scenario
from world.runtime.options import (
    DEFAULT_MARGIN_S,
    DEFAULT_MAX_LAG,
    DEFAULT_ROUND_BUDGET_S,
    RunOptions,
)


@dataclass(frozen=True)
class AgentOptions:
    """How an agent keeps time.

    mode: "lockstep" (full L generations, rounds wait for every live roster neighbour) or
    "realtime" (stop before deadline = the step's tick + dt - margin_s);
    round_budget_s: the longest a round waits for a neighbour's best before it uses the
    latest it has (None: wait while the neighbour is alive; lockstep without faults only);
    max_lag: realtime, a round of number l waits only for neighbours whose newest best of the
    step is older than l - max_lag, and uses each one's newest (None: DEFAULT_MAX_LAG in
    realtime CCPSO, 0 for the other optimisers; lockstep rounds always wait for number l
    itself, so runs are reproducible);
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

    @property
    def exact_rounds(self) -> bool:
        """Every round waits, with no time limit, for the neighbours' bests of its own number
        (lockstep without a round budget)."""
        return self.mode == "lockstep" and self.round_budget_s is None and self.max_lag is None


def resolved(options: AgentOptions, scenario: Scenario) -> AgentOptions:
    """The options with their mode's defaults filled in: a round budget in realtime or with
    faults, and the bounded staleness of realtime."""
    faults = scenario.faults.drop_best_fraction + scenario.faults.delay_best_fraction > 0
    if options.round_budget_s is None and (options.mode == "realtime" or faults):
        options = dataclasses.replace(options, round_budget_s=DEFAULT_ROUND_BUDGET_S)
    if options.max_lag is None and options.mode == "realtime":
        # CCPSO's rounds are a hundred small steps; SQP's and the exact responses' are a few
        # whole solves, each of which must see the last (docs/decisions.md, "Real-time SQP
        # waits for every exchange").
        lag = DEFAULT_MAX_LAG if scenario.mpc.optimizer == "ccpso" else 0
        options = dataclasses.replace(options, max_lag=lag)
    return options


def agent_options(
    run: RunOptions, scenario: Scenario, *, world_grace_s: float, rejoin: bool
) -> AgentOptions:
    """An agent's options from the run's, with its mode's defaults filled in."""
    options = AgentOptions(
        mode=run.mode,
        margin_s=run.margin_s,
        round_budget_s=run.round_budget_s,
        max_lag=run.max_lag,
        world_grace_s=world_grace_s,
        rejoin=rejoin,
        refine=run.refine,
    )
    return resolved(options, scenario)
