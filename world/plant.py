"""The world's plant: every robot's true state advanced by one control period."""

from __future__ import annotations

import numpy as np

from world.model import step_euler, step_exact
from world.scenario import Scenario


def advance_plant(scenario: Scenario, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """states (M, 3), applied inputs (M, 2) -> states one dt later, by the scenario's plant."""
    step = step_exact if scenario.model.plant == "exact" else step_euler
    return step(states, inputs, scenario.run.dt_s)
