"""The closed loop of all robots in one process: the reference for the distributed runtime.

Every control step all robots run their generations in synchronous rounds (one batch), the
plant advances by dt, and the step is recorded. Deterministic in the scenario and its seed.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from agents.ccpso import StepResult
from agents.controller import StepTiming, robot_rng, solve_control_step
from agents.problem import step_problem
from world.plant import advance_plant
from world.record import RunRecord, build_record, per_step_arrays
from world.scenario import Scenario

# on_step(k, states_after (M, 3), result) is called after each step, e.g. to log it.
StepObserver = Callable[[int, np.ndarray, StepResult], None]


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
    steps, horizon = scenario.step_count, scenario.mpc.horizon_steps
    nbr_index, nbr_weight = scenario.neighbor_table()
    exchange = batch_exchange(nbr_index, nbr_weight)
    rngs = [robot_rng(scenario.run.seed, j) for j in robots]

    states = np.empty((steps + 1, len(robots), 3))
    states[0] = scenario.initial
    inputs = np.empty((steps, len(robots), 2))
    plans = np.empty((steps, len(robots), horizon, 2))
    per_step = per_step_arrays(steps, len(robots), scenario.ccpso.generations)
    previous = np.zeros((len(robots), horizon, 2))
    for k in range(steps):
        problem = step_problem(scenario, k, states[k], robots)
        timing = StepTiming()
        result = solve_control_step(
            scenario, problem, previous, rngs, exchange, optimizer=solver, timing=timing
        )
        plans[k] = result.plan
        inputs[k] = result.plan[:, 0]
        states[k + 1] = advance_plant(scenario, states[k], inputs[k])
        previous = result.plan
        _store(per_step, k, result, timing.compute_s / len(robots))
        if on_step is not None:
            on_step(k, states[k + 1], result)
    return build_record(scenario, states, inputs, plans, per_step)


def _store(per_step: dict[str, np.ndarray], k: int, result: StepResult, compute_s: float) -> None:
    per_step["repaired"][k] = result.repaired
    per_step["generations"][k] = result.generations
    per_step["terminal_residual"][k] = result.terminal_residual
    per_step["opening_residual"][k] = result.opening_residual
    per_step["cost"][k] = result.cost
    width = min(result.cost_history.shape[1], per_step["cost_history"].shape[2])
    per_step["cost_history"][k, :, :width] = result.cost_history[:, :width]
    per_step["compute_s"][k] = compute_s
