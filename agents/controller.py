"""One control step of a batch of robots: CCPSO generations in synchronous rounds.

The rounds go through an `exchange` callable, so the same code runs all robots in one process
(the exchange reads the batch's own global bests) and one robot per process (the exchange
publishes on Zenoh and waits for the neighbours).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agents.ccpso import StepResult, finish_step, init_swarm, run_generation, shifted_plan
from agents.problem import StepProblem
from world.scenario import Scenario

# exchange(number, own_plans (B, N, 2)) -> neighbours' plans (B, K, N, 2) of the same number.
# Number 0 is each robot's opening plan (its shifted previous plan), l >= 1 its global best
# after generation l.
Exchange = Callable[[int, np.ndarray], np.ndarray]


def robot_rng(seed: int, robot: int) -> np.random.Generator:
    """Robot j's random stream, the same in every process."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(robot,)))


@dataclass
class StepTiming:
    """Wall time of the step's optimisation, seconds (not part of any deterministic output)."""

    compute_s: float = 0.0


class StepSearch:
    """One control step's CCPSO search for a batch of robots, which can be stopped, asked for
    its answer and resumed: an agent in realtime reports the best so far before its deadline,
    then goes on refining while the tick is still ahead (the generations of one search, split
    into parts, are the generations of one uninterrupted search).

    previous_plans: (B, N, 2) each robot's final plan of the previous step (zeros at k = 0);
    rngs: one generator per robot of the batch, in batch order. The opening exchange (number
    0, the shifted previous plans) happens here.
    """

    def __init__(
        self,
        scenario: Scenario,
        problem: StepProblem,
        previous_plans: np.ndarray,
        rngs: list[np.random.Generator],
        exchange: Exchange,
        timing: StepTiming | None = None,
    ) -> None:
        self.started = time.perf_counter()
        self.config = scenario.ccpso
        self.problem, self.rngs, self.exchange, self.timing = problem, rngs, exchange, timing
        particles, steps = self.config.particles, problem.horizon_steps
        self.opening = shifted_plan(previous_plans)
        uniform = np.stack([rng.random((particles, steps, 2)) for rng in rngs])
        self.swarm = init_swarm(problem, uniform, self.opening if self.config.warm_start else None)
        self.nbr_plans = exchange(0, self.opening)
        self.history = np.full((len(rngs), self.config.generations), np.nan)
        # R1, R2 of (9b), drawn per generation
        self.pair = np.empty((len(rngs), 2, particles, steps, 2))

    @property
    def generations(self) -> int:
        """Generations run so far."""
        return self.swarm.generation

    @property
    def complete(self) -> bool:
        """All L generations run."""
        return self.swarm.generation >= self.config.generations

    def run(self, stop_early: Callable[[int], bool] | None = None) -> None:
        """Run generations until all L are done or stop_early(l) says True; it is asked before
        each generation l >= 2 (the anytime property: every global best is a repaired plan)."""
        swarm, rngs, pair = self.swarm, self.rngs, self.pair
        for generation in range(swarm.generation + 1, self.config.generations + 1):
            if stop_early is not None and generation > 1 and stop_early(generation):
                break
            for row, rng in enumerate(rngs):
                rng.random(out=pair[row])
            run_generation(self.problem, swarm, self.nbr_plans, self.config, pair)
            self.history[:, generation - 1] = swarm.global_cost
            self.nbr_plans = self.exchange(generation, swarm.global_best)

    def result(self) -> StepResult:
        """The step's answer so far (copies: resuming the search does not change it)."""
        swarm = self.swarm
        result = finish_step(
            self.problem,
            swarm.global_best.copy(),
            self.opening,
            self.nbr_plans,
            swarm.generation,
            swarm.global_ok.copy(),
            self.history.copy(),
        )
        if self.timing is not None:
            self.timing.compute_s = time.perf_counter() - self.started
        return result


def solve_step(
    scenario: Scenario,
    problem: StepProblem,
    previous_plans: np.ndarray,
    rngs: list[np.random.Generator],
    exchange: Exchange,
    *,
    stop_early: Callable[[int], bool] | None = None,
    timing: StepTiming | None = None,
) -> StepResult:
    """Run up to L generations for the robots of `problem` and return their step result
    (StepSearch, run once; the arguments are its and its `run`'s)."""
    search = StepSearch(scenario, problem, previous_plans, rngs, exchange, timing)
    search.run(stop_early)
    return search.result()


def solve_control_step(
    scenario: Scenario,
    problem: StepProblem,
    previous_plans: np.ndarray,
    rngs: list[np.random.Generator],
    exchange: Exchange,
    *,
    optimizer: str | None = None,
    stop_early: Callable[[int], bool] | None = None,
    timing: StepTiming | None = None,
) -> StepResult:
    """One step with `optimizer` (default: the scenario's): CCPSO, or the SQP baseline, which
    exchanges plans once per step and runs to convergence (no stop_early, no random stream).
    In-process and in an agent process alike."""
    if (optimizer or scenario.mpc.optimizer) == "sqp":
        from agents.sqp import solve_step_sqp  # SciPy only where the baseline runs

        return solve_step_sqp(scenario, problem, previous_plans, exchange, timing=timing)
    return solve_step(
        scenario, problem, previous_plans, rngs, exchange, stop_early=stop_early, timing=timing
    )
