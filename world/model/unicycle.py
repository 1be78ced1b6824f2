"""Unicycle kinematics: the Euler prediction model of the agents and the exact plant of the world.

Every function is batch-first: leading axes are free (robots in the world, particles in an agent).
"""

from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi


def wrap_angle(angle_rad: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]; elementwise, any shape."""
    return angle_rad - TWO_PI * np.ceil((angle_rad - np.pi) / TWO_PI)


def predict_euler(
    state: np.ndarray, plan: np.ndarray, dt_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll a plan out with forward Euler, the model the repair geometry assumes.

    state: (..., 3) [x_m, y_m, theta_rad] at t_k.
    plan: (..., N, 2) [v_mps, omega_radps] for steps 0..N-1.
    Returns x, y, theta, each (..., N + 1): entry m is the predicted state at t_k + m dt.
    X_{m+1} depends on theta_m, not on omega_m.
    """
    lead = plan.shape[:-2]
    steps = plan.shape[-2]
    theta = np.empty((*lead, steps + 1))
    theta[..., 0] = state[..., 2]
    np.cumsum(plan[..., 1] * dt_s, axis=-1, out=theta[..., 1:])
    theta[..., 1:] += state[..., 2, None]
    x = np.empty_like(theta)
    y = np.empty_like(theta)
    x[..., 0] = state[..., 0]
    y[..., 0] = state[..., 1]
    step_m = plan[..., 0] * dt_s
    np.cumsum(step_m * np.cos(theta[..., :-1]), axis=-1, out=x[..., 1:])
    np.cumsum(step_m * np.sin(theta[..., :-1]), axis=-1, out=y[..., 1:])
    x[..., 1:] += state[..., 0, None]
    y[..., 1:] += state[..., 1, None]
    return x, y, theta


def predict_states(state: np.ndarray, plan: np.ndarray, dt_s: float) -> np.ndarray:
    """Euler rollout as states: (..., 3), (..., N, 2) -> (..., N + 1, 3)."""
    return np.stack(predict_euler(state, plan, dt_s), axis=-1)


def step_euler(state: np.ndarray, control: np.ndarray, dt_s: float) -> np.ndarray:
    """One forward-Euler step: state (..., 3), control (..., 2) [v, omega] -> (..., 3)."""
    theta = state[..., 2]
    v = control[..., 0]
    return np.stack(
        [
            state[..., 0] + v * np.cos(theta) * dt_s,
            state[..., 1] + v * np.sin(theta) * dt_s,
            state[..., 2] + control[..., 1] * dt_s,
        ],
        axis=-1,
    )


def step_exact(state: np.ndarray, control: np.ndarray, dt_s: float) -> np.ndarray:
    """Exact unicycle motion for a control held over dt: an arc, or a line when omega = 0.

    state (..., 3), control (..., 2) -> (..., 3). Uses the half-angle form
    chord = v dt sinc(omega dt / 2 / pi) along theta + omega dt / 2, which has no division by
    a small omega.
    """
    theta = state[..., 2]
    v = control[..., 0]
    turn = control[..., 1] * dt_s
    # np.sinc(x) = sin(pi x) / (pi x), exact at x = 0.
    chord = v * dt_s * np.sinc(turn / TWO_PI)
    mid = theta + 0.5 * turn
    return np.stack(
        [state[..., 0] + chord * np.cos(mid), state[..., 1] + chord * np.sin(mid), theta + turn],
        axis=-1,
    )
