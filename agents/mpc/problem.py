"""One control step's optimisation problem (6) for a batch of robots, and its cost (5).

Batch axis B is robots: the in-process loop solves all M robots at once, an agent process
solves B = 1. Every operation is elementwise along B and the particle axis P, and every sum runs
in a fixed order, so a robot's numbers do not depend on the batch it is solved in.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from agents.mpc.kernels import (
    KernelProblem,
    cost_batch,
    neighbourhood_batch,
)
from agents.mpc.polish import polish_plan
from agents.mpc.repair import repair_plans
from world.model.errors import desired_points, heading_error, rotate_into_robot
from world.model.scenario import Scenario
from world.model.steps import StepResult
from world.model.unicycle import predict_euler


@dataclass(frozen=True)
class StepProblem:
    """What robots `robots` know at t_k: their states, their neighbours' states, the schedule.

    state: (B, 3); nbr_state: (B, K, 3); nbr_weight: (B, K) 1 real / 0 padding; mu: (B,);
    reference: (B, N + 1, 3) X_r at t_k + m dt; own_offset: (B, N + 1, 2);
    nbr_offset: (B, K, N + 1, 2); q: (3,) diag Q; r: (2,) diag R.
    """

    robots: tuple[int, ...]
    state: np.ndarray
    nbr_state: np.ndarray
    nbr_weight: np.ndarray
    mu: np.ndarray
    reference: np.ndarray
    own_offset: np.ndarray
    nbr_offset: np.ndarray
    q: np.ndarray
    r: np.ndarray
    dt_s: float
    v_max_mps: float
    omega_max_radps: float

    @property
    def horizon_steps(self) -> int:
        return self.reference.shape[1] - 1

    @cached_property
    def ref_xy(self) -> np.ndarray:
        """(B, N + 1, 2) the reference's positions, contiguous (computed once per step)."""
        return np.ascontiguousarray(self.reference[..., :2])

    @cached_property
    def ref_theta(self) -> np.ndarray:
        """(B, N + 1) the reference's headings, contiguous."""
        return np.ascontiguousarray(self.reference[..., 2])

    @cached_property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (2,) of a plan's [v, omega] entries (read-only)."""
        lower = np.array([0.0, -self.omega_max_radps])
        upper = np.array([self.v_max_mps, self.omega_max_radps])
        lower.flags.writeable = upper.flags.writeable = False
        return lower, upper

    @cached_property
    def gain(self) -> np.ndarray:
        """(B,) N_j + mu_j, the weight of X_jd in (14)."""
        return self.nbr_weight.sum(axis=1) + self.mu

    @cached_property
    def kernel_arrays(self) -> tuple:
        """The problem as the compiled generation takes it: a KernelProblem as a plain tuple
        (built once per step)."""
        return tuple(
            KernelProblem(
                self.state,
                self.nbr_state,
                self.nbr_weight,
                self.nbr_offset,
                self.ref_xy,
                self.ref_theta,
                self.mu,
                self.gain,
                self.own_offset,
                self.q,
                self.r,
                self.dt_s,
                self.omega_max_radps,
            )
        )


def step_problem(
    scenario: Scenario, k: int, states: np.ndarray, robots: tuple[int, ...]
) -> StepProblem:
    """Build the step-k problem of `robots` from the states of all robots (M, 3).

    Only the rows of `robots` and their neighbours are read, so an agent may leave the other
    rows unknown.
    """
    nbr_index, nbr_weight = scenario.neighbor_table()
    rows = np.asarray(robots, dtype=np.intp)
    times = scenario.horizon_times(k)
    offsets = scenario.offsets_at(times)  # (N + 1, M, 2)
    reference = scenario.reference.sample(times)  # (N + 1, 3)
    idx = nbr_index[rows]  # (B, K)
    weight = nbr_weight[rows]
    # Padding slots read robot 0, which an agent may not know: zero them, never NaN * 0.
    nbr_state = np.where(weight[..., None] > 0, states[idx], 0.0)
    return StepProblem(
        robots=tuple(int(j) for j in robots),
        state=states[rows].copy(),
        nbr_state=nbr_state,
        nbr_weight=weight,
        mu=scenario.mu[rows],
        reference=np.broadcast_to(reference, (len(rows), *reference.shape)).copy(),
        own_offset=np.moveaxis(offsets[:, rows], 0, 1).copy(),
        nbr_offset=np.moveaxis(offsets[:, idx], 0, 2).copy(),
        q=np.asarray(scenario.mpc.q, dtype=float),
        r=np.asarray(scenario.mpc.r, dtype=float),
        dt_s=scenario.run.dt_s,
        v_max_mps=scenario.model.v_max_mps,
        omega_max_radps=scenario.model.omega_max_radps,
    )


@dataclass(frozen=True)
class Neighbourhood:
    """The neighbours' predicted trajectories for one generation, reduced to what the cost needs.

    desired: (B, N + 1, 2) X_jd at each predicted time; nbr_theta: (B, K, N + 1); gain: (B,)
    N_j + mu_j.
    """

    desired: np.ndarray
    nbr_theta: np.ndarray
    gain: np.ndarray


def neighbourhood(problem: StepProblem, nbr_plans: np.ndarray) -> Neighbourhood:
    """Roll the neighbours' plans (B, K, N, 2) out from their current states (compiled)."""
    batch, width, steps = nbr_plans.shape[:3]
    desired = np.empty((batch, steps + 1, 2))
    nbr_theta = np.empty((batch, width, steps + 1))
    neighbourhood_batch(
        problem.nbr_state,
        np.ascontiguousarray(nbr_plans, dtype=float),
        problem.nbr_weight,
        problem.nbr_offset,
        problem.ref_xy,
        problem.mu,
        problem.own_offset,
        problem.dt_s,
        desired,
        nbr_theta,
    )
    return Neighbourhood(desired=desired, nbr_theta=nbr_theta, gain=problem.gain)


def neighbourhood_numpy(problem: StepProblem, nbr_plans: np.ndarray) -> Neighbourhood:
    """The vectorised reference of neighbourhood."""
    x, y, theta = predict_euler(problem.nbr_state, nbr_plans, problem.dt_s)
    desired = desired_points(
        np.stack([x, y], axis=-1),
        problem.nbr_offset,
        problem.nbr_weight,
        problem.reference[..., :2],
        problem.mu,
        problem.own_offset,
    )
    return Neighbourhood(desired=desired, nbr_theta=theta, gain=problem.gain)


def horizon_sum(values: np.ndarray) -> np.ndarray:
    """Sum over the last axis strictly left to right (the same bits for any batch shape)."""
    return np.cumsum(values, axis=-1)[..., -1]


def _cost_terms(problem: StepProblem, nbh: Neighbourhood) -> tuple:
    """What the compiled cost needs besides the plans, in its argument order."""
    return (
        nbh.desired,
        nbh.nbr_theta,
        problem.nbr_weight,
        problem.ref_theta,
        problem.mu,
        nbh.gain,
        problem.q,
        problem.r,
        problem.dt_s,
    )


def plan_costs(problem: StepProblem, nbh: Neighbourhood, plans: np.ndarray) -> np.ndarray:
    """J_j (5) of candidate plans (B, P, N, 2) -> (B, P), compiled (see plan_costs_numpy)."""
    out = np.empty(plans.shape[:2])
    cost_batch(
        problem.state, np.ascontiguousarray(plans, dtype=float), *_cost_terms(problem, nbh), out
    )
    return out


def plan_costs_numpy(problem: StepProblem, nbh: Neighbourhood, plans: np.ndarray) -> np.ndarray:
    """J_j (5) of candidate plans (B, P, N, 2) -> (B, P): the vectorised reference.

    J = sum_{m=1..N} (e_m^T Q e_m + u_{m-1}^T R u_{m-1}) dt + 1/2 e_N^T e_N.
    """
    errors = predicted_errors(problem, nbh, plans)
    e_x, e_y, e_theta = errors
    q = problem.q
    running = q[0] * e_x**2 + q[1] * e_y**2 + q[2] * e_theta**2
    if problem.r.any():
        running = running + problem.r[0] * plans[..., 0] ** 2 + problem.r[1] * plans[..., 1] ** 2
    terminal = 0.5 * (e_x[..., -1] ** 2 + e_y[..., -1] ** 2 + e_theta[..., -1] ** 2)
    return horizon_sum(running) * problem.dt_s + terminal


def predicted_errors(
    problem: StepProblem, nbh: Neighbourhood, plans: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted e_x, e_y, e_theta at m = 1..N of plans (B, P, N, 2), each (B, P, N)."""
    x, y, theta = predict_euler(problem.state[:, None], plans, problem.dt_s)
    x, y, theta = x[..., 1:], y[..., 1:], theta[..., 1:]
    gain = nbh.gain[:, None, None]
    z_x = gain * (nbh.desired[:, None, 1:, 0] - x)
    z_y = gain * (nbh.desired[:, None, 1:, 1] - y)
    width = nbh.nbr_theta.shape[1]
    e_theta = heading_error(
        theta,
        problem.reference[:, None, 1:, 2],
        problem.mu[:, None, None],
        [nbh.nbr_theta[:, k, None, 1:] for k in range(width)],
        [problem.nbr_weight[:, k, None, None] for k in range(width)],
    )
    e_x, e_y = rotate_into_robot(z_x, z_y, theta)
    return e_x, e_y, e_theta


def terminal_lateral_error(
    problem: StepProblem, nbh: Neighbourhood, plans: np.ndarray
) -> np.ndarray:
    """e_jy(t_k + T) of plans (B, P, N, 2) -> (B, P): what the repair drives to zero."""
    x, y, theta = predict_euler(problem.state[:, None], plans, problem.dt_s)
    gain = nbh.gain[:, None]
    dx = nbh.desired[:, None, -1, 0] - x[..., -1]
    dy = nbh.desired[:, None, -1, 1] - y[..., -1]
    return gain * (-np.sin(theta[..., -1]) * dx + np.cos(theta[..., -1]) * dy)


def finish_step(
    problem: StepProblem,
    plan: np.ndarray,
    opening_plan: np.ndarray,
    nbr_plans: np.ndarray,
    generations: int | np.ndarray,
    repaired: np.ndarray,
    cost_history: np.ndarray,
    *,
    nash_gap: bool = False,
) -> StepResult:
    """The step's answer for plan (B, N, 2), judged against the neighbours' final bests.

    generations: the generations run, or (B,) one count per robot (SQP: its iterations);
    nash_gap: also each robot's Nash gap (else NaN)."""
    nbh: Neighbourhood = neighbourhood(problem, nbr_plans)
    both = np.stack([plan, opening_plan], axis=1)
    residual = np.abs(terminal_lateral_error(problem, nbh, both))
    cost = plan_costs(problem, nbh, plan[:, None])[:, 0]
    gap = nash_gaps(problem, nbh, plan, cost) if nash_gap else np.full(len(plan), np.nan)
    return StepResult(
        plan=plan,
        cost=cost,
        nash_gap=gap,
        generations=np.full(len(plan), generations),
        repaired=repaired,
        terminal_residual=residual[:, 0],
        opening_residual=residual[:, 1],
        cost_history=cost_history,
    )


# A best response for the Nash gap: far more iterations than a polish inside the search.
BEST_RESPONSE_ITERATIONS = 100


def nash_gaps(
    problem: StepProblem, nbh: Neighbourhood, plans: np.ndarray, cost: np.ndarray
) -> np.ndarray:
    """Each robot's Nash gap (B,): cost (B,) of plans (B, N, 2) minus the cost of a local best
    response against the same neighbourhood (BEST_RESPONSE_ITERATIONS of the polish from the
    plan, then the repair), at least 0 (the plan itself is a candidate)."""
    lower, upper = problem.bounds
    best = np.array(plans, dtype=float, copy=True)
    for b in range(len(best)):
        polish_plan(
            best[b],
            problem.state[b],
            nbh.desired[b],
            nbh.nbr_theta[b],
            problem.nbr_weight[b],
            problem.ref_theta[b],
            float(problem.mu[b]),
            float(nbh.gain[b]),
            problem.q,
            problem.r,
            problem.dt_s,
            lower,
            upper,
            BEST_RESPONSE_ITERATIONS,
        )
    repaired = repair_plans(
        problem.state, best[:, None], nbh.desired[:, -1], problem.dt_s, problem.omega_max_radps
    )
    best_cost = plan_costs(problem, nbh, repaired.plans)[:, 0]
    return np.maximum(cost - best_cost, 0.0)
