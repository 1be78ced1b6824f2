"""The unicycle model and plant against closed-form answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from world.model.unicycle import predict_states, step_euler, step_exact, wrap_angle


def test_exact_plant_closes_a_circle() -> None:
    v, omega, steps = 0.3, 0.5, 40
    dt = 2 * math.pi / omega / steps
    state = np.array([1.0, -2.0, 0.7])
    centre = state[:2] + v / omega * np.array([-math.sin(0.7), math.cos(0.7)])
    radii = []
    for _ in range(steps):
        state = step_exact(state, np.array([v, omega]), dt)
        radii.append(np.hypot(*(state[:2] - centre)))
    np.testing.assert_allclose(state[:2], [1.0, -2.0], atol=1e-12)
    assert state[2] == pytest.approx(0.7 + 2 * math.pi, abs=1e-12)
    np.testing.assert_allclose(radii, v / omega, rtol=1e-12)


def test_euler_converges_to_the_arc_at_first_order() -> None:
    state = np.array([0.0, 0.0, 0.3])
    control = np.array([0.5, 1.2])
    horizon_s = 2.0
    exact = step_exact(state, control, horizon_s)
    errors = []
    for steps in (10, 20, 40, 80):
        s = state
        for _ in range(steps):
            s = step_euler(s, control, horizon_s / steps)
        errors.append(np.hypot(*(s[:2] - exact[:2])))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    np.testing.assert_allclose(ratios, 2.0, rtol=0.1)


@pytest.mark.parametrize("omega", [0.0, 1e-300, -1e-12, 1e-9])
def test_straight_line_without_division_by_a_small_omega(omega: float) -> None:
    state = np.array([1.0, 2.0, -0.4])
    out = step_exact(state, np.array([0.4, omega]), 0.5)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(
        out[:2], [1.0 + 0.2 * math.cos(-0.4), 2.0 + 0.2 * math.sin(-0.4)], atol=1e-9
    )


def test_prediction_is_the_euler_recursion_and_x_next_ignores_omega_now() -> None:
    rng = np.random.default_rng(3)
    plan = np.stack([rng.uniform(0, 0.5, 10), rng.uniform(-1.5, 1.5, 10)], axis=-1)
    state = np.array([0.2, -0.1, 2.0])
    predicted = predict_states(state, plan, 0.2)
    s = state
    for m in range(10):
        np.testing.assert_allclose(predicted[m], s, atol=1e-13)
        s = step_euler(s, plan[m], 0.2)
    np.testing.assert_allclose(predicted[10], s, atol=1e-13)
    bent = plan.copy()
    bent[4, 1] += 1.0
    moved = predict_states(state, bent, 0.2)
    np.testing.assert_array_equal(moved[5, :2], predicted[5, :2])


def test_wrap_angle_is_half_open_at_minus_pi() -> None:
    angles = np.array([math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.1, 2 * math.pi - 0.1])
    wrapped = wrap_angle(angles)
    np.testing.assert_allclose(wrapped, [math.pi, math.pi, math.pi, math.pi, 0.1, -0.1], atol=1e-12)
    assert np.all((wrapped > -math.pi) & (wrapped <= math.pi))
