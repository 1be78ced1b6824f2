"""What the world view draws at one control step, computed from the scenario and the telemetry.

Pure numpy on top of world/: no rerun here, so the geometry is tested without a recording.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from world.model.errors import desired_points, error_norm, robot_errors
from world.model.scenario import Scenario
from world.model.steps import LIVE_FIELDS, StepTelemetry
from world.model.unicycle import predict_states


class TelemetryError(ValueError):
    """A telemetry message that does not fit the scenario; the message names the field."""


@dataclass(frozen=True)
class StepScene:
    """Control step k at t_s, M robots, horizon N, E graph edges; world frame, metres, radians.

    reference: (3,) X_r(t_k) [x_m, y_m, theta_rad]; states: (M, 3) true states;
    desired_xy_m: (M, 2) desired points X_jd (14) from the neighbours' true states and the pattern
    in force at t_k; predicted: (M, N + 1, 3) each plan rolled out with the prediction model;
    centre_xy_m: (2,) mean robot position; edges: (E, 2) robot index pairs of the graph;
    error_robot: (M, 3) e_j (2) in the robot frame; error_robot_q: (M,) sqrt(e_j^T Q e_j);
    error: e(t_k) = sqrt(mean_j e_j^T Q e_j).
    """

    k: int
    t_s: float
    reference: np.ndarray
    states: np.ndarray
    desired_xy_m: np.ndarray
    predicted: np.ndarray
    centre_xy_m: np.ndarray
    edges: np.ndarray
    error_robot: np.ndarray
    error_robot_q: np.ndarray
    error: float


def graph_edges(scenario: Scenario) -> np.ndarray:
    """(E, 2) pairs i < j with i in N_j or j in N_i, sorted: each link drawn once."""
    pairs = sorted(
        {(min(i, j), max(i, j)) for j, nbrs in enumerate(scenario.neighbors) for i in nbrs}
    )
    return np.array(pairs, dtype=np.intp).reshape(-1, 2)


def reference_path(scenario: Scenario) -> np.ndarray:
    """(K + 1, 2) the reference position at every control instant of the run, metres."""
    t = np.arange(scenario.step_count + 1) * scenario.run.dt_s
    return scenario.reference.sample(t)[:, :2]


def world_bounds_m(scenario: Scenario, margin_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper (2,) corners of a box holding the path, the start and the formations."""
    path = reference_path(scenario)
    reach = max(np.abs(np.array(p.offsets)).max() for p in scenario.formation)
    pts = np.concatenate([path - reach, path + reach, np.asarray(scenario.initial)[:, :2]])
    return pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m


def check_telemetry(scenario: Scenario, telemetry: StepTelemetry) -> None:
    """Raise TelemetryError unless every array has the scenario's shape and is finite."""
    m, n = scenario.robot_count, scenario.mpc.horizon_steps
    shapes = {
        "states": (m, 3),
        "inputs": (m, 2),
        "plans": (m, n, 2),
        **{f.name: (m,) for f in LIVE_FIELDS if not f.shape},  # per-generation ones below
    }
    if not 0 <= telemetry.k <= scenario.step_count:
        raise TelemetryError(f"k: must be in [0, {scenario.step_count}], got {telemetry.k!r}")
    if not np.isfinite(telemetry.t_s):
        raise TelemetryError(f"t_s: must be finite, got {telemetry.t_s!r}")
    for name, shape in shapes.items():
        value = np.asarray(getattr(telemetry, name))
        if value.shape != shape:
            raise TelemetryError(f"{name}: must have shape {shape}, got {value.shape}")
    for name in ("states", "inputs", "plans"):
        if not np.isfinite(getattr(telemetry, name)).all():
            raise TelemetryError(f"{name}: must be finite")
    history = np.asarray(telemetry.cost_history)
    if history.ndim != 2 or history.shape[0] != m:
        raise TelemetryError(f"cost_history: must have shape ({m}, L), got {history.shape}")


def step_scene(scenario: Scenario, telemetry: StepTelemetry) -> StepScene:
    """The geometry of step k; the errors use the pattern in force at t_k, as e(t) does."""
    t = np.array([telemetry.t_s])
    states = np.asarray(telemetry.states, dtype=float)
    reference = scenario.reference.sample(t)  # (1, 3)
    offsets = scenario.offsets_at(t)  # (1, M, 2)
    nbr_index, nbr_weight = scenario.neighbor_table()
    mu = scenario.mu
    nbr_xy = states[nbr_index, :2][:, :, None, :]  # (M, K, 1, 2)
    nbr_off = offsets[0][nbr_index][:, :, None, :]  # (M, K, 1, 2)
    desired = desired_points(
        nbr_xy,
        nbr_off,
        nbr_weight,
        np.broadcast_to(reference[None, :, :2], (len(mu), 1, 2)),
        mu,
        offsets[0][:, None, :],
    )[:, 0]  # (M, 2)
    errors = robot_errors(states[None], offsets, reference, nbr_index, nbr_weight, mu)[0]
    q = np.asarray(scenario.mpc.q)
    return StepScene(
        k=telemetry.k,
        t_s=float(telemetry.t_s),
        reference=reference[0],
        states=states,
        desired_xy_m=desired,
        predicted=predict_states(
            states, np.asarray(telemetry.plans, dtype=float), scenario.run.dt_s
        ),
        centre_xy_m=states[:, :2].mean(axis=0),
        edges=graph_edges(scenario),
        error_robot=errors,
        error_robot_q=np.sqrt(np.sum(errors**2 * q, axis=-1)),
        error=float(error_norm(errors[None], q)[0]),
    )
