"""The formation error (2), the desired point (14), e(t) and E_T, against hand-made cases."""

from __future__ import annotations

import math

import numpy as np

from world.model.errors import error_norm, performance_index, robot_errors
from world.model.record import evaluate_states
from world.model.scenario import Scenario
from world.model.scenario_file import default_scenario


def _on_formation(scenario: Scenario, t_s: float) -> np.ndarray:
    ref = scenario.reference.sample(np.array([t_s]))[0]
    offsets = scenario.offsets_at(np.array([t_s]))[0]
    states = np.empty((scenario.robot_count, 3))
    states[:, :2] = ref[:2] + offsets
    states[:, 2] = ref[2]
    return states


def _errors(scenario: Scenario, states: np.ndarray, t_s: float) -> np.ndarray:
    index, weight = scenario.neighbor_table()
    t = np.array([t_s])
    return robot_errors(
        states[None],
        scenario.offsets_at(t),
        scenario.reference.sample(t),
        index,
        weight,
        scenario.mu,
    )[0]


def test_error_is_zero_on_the_formation() -> None:
    scenario = default_scenario()
    for t_s in (0.0, 12.3, 50.0, 77.7):
        np.testing.assert_allclose(
            _errors(scenario, _on_formation(scenario, t_s), t_s), 0, atol=1e-12
        )


def test_formation_part_is_translation_invariant() -> None:
    scenario = default_scenario()
    rng = np.random.default_rng(0)
    states = rng.normal(size=(5, 3))
    shifted = states.copy()
    shifted[:, :2] += [3.0, -7.0]
    # Followers (mu = 0) see only the formation part.
    followers = [j for j in range(5) if j not in scenario.leaders]
    np.testing.assert_allclose(
        _errors(scenario, states, 5.0)[followers],
        _errors(scenario, shifted, 5.0)[followers],
        atol=1e-12,
    )


def test_error_equals_the_definition_written_out() -> None:
    """z_je = sum_i ((P_j - P_i) - (X_j - X_i)) + mu_j (X_r - X_j + P_j), rotated into robot j."""
    scenario = default_scenario()
    rng = np.random.default_rng(1)
    states = rng.normal(size=(5, 3)) * [1.0, 1.0, 3.0]
    t_s = 10.0
    ref = scenario.reference.sample(np.array([t_s]))[0]
    offsets = scenario.offsets_at(np.array([t_s]))[0]
    expected = np.empty((5, 3))
    for j in range(5):
        p_j = np.array([*offsets[j], 0.0])
        z = np.zeros(3)
        for i in scenario.neighbors[j]:
            p_i = np.array([*offsets[i], 0.0])
            d = (p_j - p_i) - (states[j] - states[i])
            d[2] = -math.remainder(states[j, 2] - states[i, 2], 2 * math.pi)
            z += d
        if j in scenario.leaders:
            d = ref - states[j] + p_j
            d[2] = math.remainder(ref[2] - states[j, 2], 2 * math.pi)
            z += d
        c, s = math.cos(states[j, 2]), math.sin(states[j, 2])
        expected[j] = [c * z[0] + s * z[1], -s * z[0] + c * z[1], z[2]]
    np.testing.assert_allclose(_errors(scenario, states, t_s), expected, atol=1e-12)


def test_heading_error_wraps_across_pi() -> None:
    scenario = default_scenario()
    states = _on_formation(scenario, 0.0)
    states[:, 2] = math.pi - 0.01
    states[0, 2] = -math.pi + 0.01  # 0.02 rad away, across the cut
    errors = _errors(scenario, states, 0.0)
    # robot 0's neighbours are 1 and 4, both at pi - 0.01: e_theta = 2 * (-0.02) + 0 (mu_0 = 0)
    assert abs(errors[0, 2] + 0.04) < 1e-9


def test_error_norm_and_index() -> None:
    errors = np.array([[[1.0, 0.0, 0.0], [0.0, 2.0, 10.0]]])
    q = np.array([0.1, 0.1, 0.001])
    assert error_norm(errors, q)[0] == math.sqrt((0.1 + 0.4 + 0.1) / 2)
    assert performance_index(np.array([1.0, 2.0, 3.0]), 0.5) == 1.5


def test_initial_error_of_the_paper_scenario() -> None:
    scenario = default_scenario()
    evaluation = evaluate_states(scenario, np.array(scenario.initial)[None])
    assert abs(evaluation.error[0] - 0.78) < 0.01
