"""The world's plant: every robot's true state advanced by one control period."""

from __future__ import annotations

import numpy as np

from world.model.scenario import Scenario
from world.model.unicycle import step_euler, step_exact


def aged_plan(plan: np.ndarray, age: int) -> np.ndarray:
    """A plan (..., N, 2) `age` >= 0 steps after it was made: its inputs from step `age` on,
    padded with stops (v = omega = 0) at the end; all stops once age >= N."""
    steps = plan.shape[-2]
    aged = np.zeros_like(plan)
    if age < steps:
        aged[..., : steps - age, :] = plan[..., age:, :]
    return aged


def advance_plant(scenario: Scenario, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """states (M, 3), applied inputs (M, 2) -> states one dt later, by the scenario's plant."""
    step = step_exact if scenario.model.plant == "exact" else step_euler
    return step(states, inputs, scenario.run.dt_s)
