"""The repair: terminal e_jy is zero to round-off, inputs stay in bounds, failures are reported."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.mpc.repair import repair_plans, repair_plans_numpy

DT_S = 0.2
OMEGA_MAX = math.pi / 2
V_MAX = 0.5


def _cases(seed: int, batch: int, particles: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    states = np.column_stack(
        [rng.uniform(-3, 3, batch), rng.uniform(-3, 3, batch), rng.uniform(-10, 10, batch)]
    )
    plans = np.stack(
        [
            rng.uniform(0, V_MAX, (batch, particles, 10)),
            rng.uniform(-OMEGA_MAX, OMEGA_MAX, (batch, particles, 10)),
        ],
        axis=-1,
    )
    targets = states[:, :2] + rng.uniform(-1.5, 1.5, (batch, 2))
    return states, plans, targets


def _terminal_errors(
    state: np.ndarray, plan: np.ndarray, target: np.ndarray
) -> tuple[float, float]:
    """(e_x, e_y) at t_k + T in the robot frame, by the Euler recursion written out."""
    x, y, theta = state
    for v, omega in plan:
        x, y, theta = (
            x + v * math.cos(theta) * DT_S,
            y + v * math.sin(theta) * DT_S,
            theta + omega * DT_S,
        )
    dx, dy = target[0] - x, target[1] - y
    return math.cos(theta) * dx + math.sin(theta) * dy, -math.sin(theta) * dx + math.cos(theta) * dy


def test_repaired_plans_meet_the_terminal_constraint_in_bounds() -> None:
    states, plans, targets = _cases(seed=7, batch=40, particles=50)  # 2000 cases
    result = repair_plans(states, plans, targets, DT_S, OMEGA_MAX)
    assert result.plans.shape == plans.shape
    assert np.all(result.plans[..., 1] >= -OMEGA_MAX) and np.all(result.plans[..., 1] <= OMEGA_MAX)
    np.testing.assert_array_equal(result.plans[..., 0], plans[..., 0])  # v is never touched
    repaired = unrepaired = 0
    for b in range(states.shape[0]):
        for p in range(plans.shape[1]):
            e_x, e_y = _terminal_errors(states[b], result.plans[b, p], targets[b])
            if result.ok[b, p]:
                repaired += 1
                assert abs(e_y) <= 1e-9, (b, p, e_y)
                assert e_x >= 0.0  # the terminal heading faces X_jd, not away
            else:
                unrepaired += 1
                assert abs(e_y) > 1e-9  # reported as unrepaired because it is
    print(f"repaired {repaired}, could not repair {unrepaired} of {repaired + unrepaired}")
    assert repaired >= 1000
    assert unrepaired > 0  # random plans include hopeless ones, and they are reported, not hidden


def test_compiled_repair_matches_the_vectorised_reference() -> None:
    states, plans, targets = _cases(seed=11, batch=20, particles=50)
    compiled = repair_plans(states, plans, targets, DT_S, OMEGA_MAX)
    reference = repair_plans_numpy(states[:, None], plans, targets[:, None], DT_S, OMEGA_MAX)
    np.testing.assert_array_equal(compiled.ok, reference.ok)
    np.testing.assert_array_equal(compiled.stages, reference.stages)
    np.testing.assert_allclose(compiled.plans, reference.plans, atol=1e-11)


def test_a_plan_that_ends_on_the_target_is_left_alone() -> None:
    state = np.array([[0.0, 0.0, 0.0]])
    plan = np.tile([0.25, 0.0], (1, 1, 10, 1))  # straight ahead 0.5 m
    result = repair_plans(state, plan, np.array([[0.5, 0.0]]), DT_S, OMEGA_MAX)
    assert result.ok[0, 0] and result.stages[0, 0] == 0
    np.testing.assert_array_equal(result.plans, plan)


def test_a_small_correction_touches_only_the_last_turn_rate() -> None:
    state = np.array([[0.0, 0.0, 0.0]])
    plan = np.tile([0.25, 0.0], (1, 1, 10, 1))
    target = np.array([[1.0, 0.05]])  # slightly left, far ahead
    result = repair_plans(state, plan, target, DT_S, OMEGA_MAX)
    assert result.ok[0, 0] and result.stages[0, 0] == 1
    np.testing.assert_array_equal(result.plans[0, 0, :-1], plan[0, 0, :-1])
    expected_heading = math.atan2(0.05, 0.5)
    assert result.plans[0, 0, -1, 1] == pytest.approx(expected_heading / DT_S, rel=1e-12)


def test_target_behind_needs_the_whole_horizon_or_fails() -> None:
    state = np.array([[0.0, 0.0, 0.0]])
    plan = np.tile([0.1, 0.0], (1, 1, 10, 1))
    behind = repair_plans(state, plan, np.array([[-1.0, 0.0]]), DT_S, OMEGA_MAX)
    # Turning round takes pi rad = the whole budget of 10 * pi/2 * 0.2: the earliest turns saturate.
    assert behind.stages[0, 0] >= 9
    _, e_y = _terminal_errors(state[0], behind.plans[0, 0], np.array([-1.0, 0.0]))
    assert (abs(e_y) <= 1e-9) == bool(behind.ok[0, 0])


def test_a_plan_ending_within_the_tolerance_counts_as_met_and_is_kept() -> None:
    state = np.array([[0.0, 0.0, 0.0]])
    plan = np.tile([0.25, 0.0], (1, 1, 10, 1))  # ends at (0.5, 0)
    near = np.array([[0.5, 0.008]])
    kept = repair_plans(state, plan, near, DT_S, OMEGA_MAX, at_target_m=0.01)
    assert kept.ok[0, 0] and kept.stages[0, 0] == 0
    np.testing.assert_array_equal(kept.plans, plan)
    exact = repair_plans(state, plan, near, DT_S, OMEGA_MAX)  # the default tolerance is 1e-9
    assert exact.ok[0, 0] and exact.stages[0, 0] >= 1
    assert abs(_terminal_errors(state[0], exact.plans[0, 0], near[0])[1]) <= 1e-9
