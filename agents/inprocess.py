"""The closed loop of all robots in one process: the reference for the distributed runtime.

Every control step all robots run their generations in synchronous rounds (one batch), then the
step is applied by the same `ClosedLoop.apply` the world process calls. Deterministic in the
scenario and its seed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from agents.mpc.problem import step_problem
from agents.mpc.solver import StepTiming, robot_rng, solve_step
from world.model.record import RunRecord, record_of
from world.model.scenario import Scenario
from world.model.steps import ClosedLoop, report_from_result

# on_step(telemetry) is called with each applied step's StepTelemetry, e.g. to log it.
StepObserver = Callable[[Any], None]


def batch_exchange(nbr_index: np.ndarray, nbr_weight: np.ndarray):
    """An exchange in which every robot of the batch reads its neighbours' plans directly."""
    real = nbr_weight[..., None, None] > 0

    def exchange(number: int, plans: np.ndarray) -> np.ndarray:
        return np.where(real, plans[nbr_index], 0.0)

    return exchange


def run_inprocess(
    scenario: Scenario,
    *,
    on_step: StepObserver | None = None,
    solver: str | None = None,
) -> RunRecord:
    """Run the scenario's closed loop in this process and return its record."""
    robots = tuple(range(scenario.robot_count))
    exchange = batch_exchange(*scenario.neighbor_table())
    rngs = [robot_rng(scenario.run.seed, j) for j in robots]
    loop = ClosedLoop(scenario)
    previous = np.zeros((len(robots), scenario.mpc.horizon_steps, 2))
    for k in range(scenario.step_count):
        problem = step_problem(scenario, k, loop.states[k], robots)
        timing = StepTiming()
        result = solve_step(
            scenario, problem, previous, rngs, exchange, optimizer=solver, timing=timing
        )
        compute_s = timing.compute_s / len(robots)
        reports = {
            j: report_from_result(result, j, k=k, robot=j, compute_s=compute_s) for j in robots
        }
        loop.apply(k, reports)
        previous = result.plan
        if on_step is not None:
            on_step(loop.telemetry(k))
    return record_of(loop)
