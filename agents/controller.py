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
    """Run up to L generations for the robots of `problem` and return their step result.

    previous_plans: (B, N, 2) each robot's final plan of the previous step (zeros at k = 0).
    rngs: one generator per robot of the batch, in batch order.
    stop_early(l): asked before generation l >= 2; True ends the step with the best so far
    (the anytime property: every global best is a repaired plan).
    """
    config = scenario.ccpso
    start = time.perf_counter()
    particles, steps = config.particles, problem.horizon_steps
    opening = shifted_plan(previous_plans)
    uniform = np.stack([rng.random((particles, steps, 2)) for rng in rngs])
    swarm = init_swarm(problem, uniform, opening if config.warm_start else None)
    nbr_plans = exchange(0, opening)
    history = np.full((len(rngs), config.generations), np.nan)
    pair = np.empty((len(rngs), 2, particles, steps, 2))  # R1, R2 of (9b), drawn per generation
    for generation in range(1, config.generations + 1):
        if stop_early is not None and generation > 1 and stop_early(generation):
            break
        for row, rng in enumerate(rngs):
            rng.random(out=pair[row])
        run_generation(problem, swarm, nbr_plans, config, pair)
        history[:, generation - 1] = swarm.global_cost
        nbr_plans = exchange(generation, swarm.global_best)
    result = finish_step(
        problem,
        swarm.global_best.copy(),
        opening,
        nbr_plans,
        swarm.generation,
        swarm.global_ok.copy(),
        history,
    )
    if timing is not None:
        timing.compute_s = time.perf_counter() - start
    return result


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
