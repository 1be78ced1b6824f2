"""The one solver interface: a control step's search that can run, stop, resume and answer.

Every optimiser (CCPSO, the SQP baseline, any later one) is a class with the `StepSolver`
methods, registered in `SOLVERS`; `start_step` builds the scenario's one for a step. Rounds go
through an `exchange` callable, so the same search runs all robots in one process (the
exchange reads the batch's own plans) and one robot per process (it publishes on Zenoh and
waits for the neighbours).
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agents.mpc.problem import StepProblem, finish_step
from world.model.scenario import Scenario
from world.model.steps import StepResult

# exchange(number, own_plans (B, N, 2)) -> neighbours' plans (B, K, N, 2) of the same number.
# Number 0 is each robot's opening plan (its shifted previous plan), l >= 1 its plan after
# round l (CCPSO: its global best after generation l).
Exchange = Callable[[int, np.ndarray], np.ndarray]
# stop_early(l) -> True to stop before round l (the anytime stop of real time). One that also
# has near_stop(n) -> whether the stop comes within n more rounds lets CCPSO polish its last
# rounds before the stop, as it does its last rounds of L (agents/runtime/clock.py).
StopEarly = Callable[[int], bool]

# Optimiser name -> (module, class); imported on first use, so SciPy loads only where SQP runs.
SOLVERS: dict[str, tuple[str, str]] = {
    "ccpso": ("agents.mpc.ccpso", "CcpsoSearch"),
    "sqp": ("agents.mpc.sqp", "SqpSearch"),
    "central": ("agents.mpc.central", "CentralSearch"),
    "central-free": ("agents.mpc.central", "CentralFreeSearch"),
    "exact": ("agents.mpc.central", "ExactSearch"),
    "exact-1": ("agents.mpc.central", "ExactOneSearch"),
}


def robot_rng(seed: int, robot: int) -> np.random.Generator:
    """Robot j's random stream, the same in every process."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(robot,)))


@dataclass
class StepTiming:
    """Wall time of the step's optimisation, seconds (not part of any deterministic output)."""

    compute_s: float = 0.0


class StepSolver(Protocol):
    """One control step's search for a batch of robots.

    Built with (scenario, problem, previous_plans (B, N, 2), rngs, exchange, timing); the
    opening exchange (number 0) happens in the constructor. `run` goes on until the search is
    complete or stop_early says stop; `result` answers with the best so far (a copy: resuming
    does not change it), and `run` may be called again to resume.
    """

    @property
    def generations(self) -> int: ...

    @property
    def complete(self) -> bool: ...

    def run(self, stop_early: StopEarly | None = None) -> None: ...

    def result(self) -> StepResult: ...


def start_step(
    scenario: Scenario,
    problem: StepProblem,
    previous_plans: np.ndarray,
    rngs: list[np.random.Generator],
    exchange: Exchange,
    *,
    optimizer: str | None = None,
    timing: StepTiming | None = None,
) -> StepSolver:
    """The step's search with `optimizer` (default: the scenario's), opening exchange done.

    previous_plans: (B, N, 2) each robot's final plan of the previous step (zeros at k = 0);
    rngs: one generator per robot of the batch, in batch order."""
    module, name = SOLVERS[optimizer or scenario.mpc.optimizer]
    solver_class = getattr(importlib.import_module(module), name)
    return solver_class(scenario, problem, previous_plans, rngs, exchange, timing)


def solve_step(
    scenario: Scenario,
    problem: StepProblem,
    previous_plans: np.ndarray,
    rngs: list[np.random.Generator],
    exchange: Exchange,
    *,
    optimizer: str | None = None,
    stop_early: StopEarly | None = None,
    timing: StepTiming | None = None,
) -> StepResult:
    """One step's search run once (start_step, run, result)."""
    search = start_step(
        scenario, problem, previous_plans, rngs, exchange, optimizer=optimizer, timing=timing
    )
    search.run(stop_early)
    return search.result()


class OneShotSearch:
    """The base of a search that is complete after one `run` (stop_early is not asked, there is
    nothing to resume): the SQP baseline and the CasADi references. The constructor makes the
    opening exchange; a subclass's `run` sets plans (B, N, 2), iterations, converged (B,) and
    history (B, L) (NaN where it has none), exchanges its answer, and sets solved."""

    def __init__(
        self,
        scenario: Scenario,
        problem: StepProblem,
        previous_plans: np.ndarray,
        exchange: Exchange,
        timing: StepTiming | None,
    ) -> None:
        self.started = time.perf_counter()
        self.scenario, self.problem = scenario, problem
        self.exchange, self.timing = exchange, timing
        self.opening = self.opening_plans(previous_plans)
        self.nbr_plans = exchange(0, self.opening)
        batch = len(self.opening)
        self.plans = self.opening.copy()
        self.iterations = np.zeros(batch, dtype=np.int64)
        self.converged = np.zeros(batch, dtype=bool)
        self.history = np.full((batch, scenario.ccpso.generations), np.nan)
        self.solved = False

    def opening_plans(self, previous_plans: np.ndarray) -> np.ndarray:
        """Round 0's plans: the previous plans shifted by one step."""
        return shifted_plan(previous_plans)

    @property
    def generations(self) -> int:
        return int(self.iterations.max(initial=0))

    @property
    def complete(self) -> bool:
        return self.solved

    def result(self) -> StepResult:
        result = finish_step(
            self.problem,
            self.plans.copy(),
            self.opening,
            self.nbr_plans,
            self.iterations.copy(),
            self.converged.copy(),
            self.history.copy(),
            nash_gap=self.scenario.mpc.nash_gap,
        )
        if self.timing is not None:
            self.timing.compute_s = time.perf_counter() - self.started
        return result


def shifted_plan(plan: np.ndarray) -> np.ndarray:
    """The previous step's plan moved one step on, its last input repeated: (..., N, 2)."""
    return np.concatenate([plan[..., 1:, :], plan[..., -1:, :]], axis=-2)
