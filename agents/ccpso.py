"""CCPSO (Algorithm 1, (9), (17)): one swarm per robot, batched over robots.

The optimiser is transport-agnostic: `run_generation` takes a robot's step problem, its swarm
and its neighbours' global bests of the previous generation, and returns the swarm of the next
generation, whose global best is what the robot publishes. The in-process loop calls it with all
robots in one batch; an agent process with its own robot only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.kernels import generation_batch, rollout_batch
from agents.problem import (
    Neighbourhood,
    StepProblem,
    neighbourhood,
    plan_costs,
    terminal_lateral_error,
)
from world.scenario import CcpsoConfig


@dataclass
class Swarm:
    """The swarms of B robots, updated in place generation by generation.

    position, velocity, best_position: (B, P, N, 2) [v, omega];
    best_cost, best_ok: (B, P); global_best: (B, N, 2); global_cost, global_ok: (B,).
    ok means the plan passed the repair (always False with repair off).
    rollout, best_rollout: (B, P, 5, N + 1), global_rollout: (B, 5, N + 1) the Euler rollouts
    (x, y, theta, cos theta, sin theta) of the evaluated particles and of the bests.
    """

    position: np.ndarray
    velocity: np.ndarray
    best_position: np.ndarray
    best_cost: np.ndarray
    best_ok: np.ndarray
    global_best: np.ndarray
    global_cost: np.ndarray
    global_ok: np.ndarray
    generation: int
    rollout: np.ndarray
    best_rollout: np.ndarray
    global_rollout: np.ndarray


@dataclass(frozen=True)
class StepResult:
    """A robot batch's answer for one control step.

    plan: (B, N, 2) the final global best; cost: (B,) its cost against the neighbours' final
    bests; generations: (B,) generations run; repaired: (B,) the plan passed the repair;
    terminal_residual: (B,) |e_jy(t_k + T)| of the plan against the neighbours' final bests;
    opening_residual: (B,) the same for the opening plan (the shifted previous plan, before any
    repair): what the repair had to remove;
    cost_history: (B, L) global-best cost after each generation.
    """

    plan: np.ndarray
    cost: np.ndarray
    generations: np.ndarray
    repaired: np.ndarray
    terminal_residual: np.ndarray
    opening_residual: np.ndarray
    cost_history: np.ndarray


def box(problem: StepProblem) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of a particle's entries, each (2,) [v, omega] (read-only)."""
    return problem.bounds


def shifted_plan(plan: np.ndarray) -> np.ndarray:
    """The previous step's plan moved one step on, its last input repeated: (..., N, 2)."""
    return np.concatenate([plan[..., 1:, :], plan[..., -1:, :]], axis=-2)


def init_swarm(problem: StepProblem, uniform: np.ndarray, warm_plan: np.ndarray | None) -> Swarm:
    """Particles uniform in the box (uniform: (B, P, N, 2) in [0, 1)), velocities zero.

    warm_plan: (B, N, 2) or None; when given it replaces particle 0 (the MPC warm start).
    """
    lower, upper = box(problem)
    position = lower + uniform * (upper - lower)
    if warm_plan is not None:
        position[:, 0] = np.clip(warm_plan, lower, upper)
    batch, particles, steps = position.shape[:3]
    best_rollout = np.empty((batch, particles, 5, steps + 1))
    rollout_batch(problem.state, position, problem.dt_s, best_rollout)
    return Swarm(
        position=position,
        velocity=np.zeros_like(position),
        best_position=position.copy(),
        best_cost=np.full((batch, particles), np.inf),
        best_ok=np.zeros((batch, particles), dtype=bool),
        global_best=position[:, 0].copy(),
        global_cost=np.full(batch, np.inf),
        global_ok=np.zeros(batch, dtype=bool),
        generation=0,
        rollout=np.empty_like(best_rollout),
        best_rollout=best_rollout,
        global_rollout=best_rollout[:, 0].copy(),
    )


def run_generation(
    problem: StepProblem,
    swarm: Swarm,
    nbr_plans: np.ndarray,
    config: CcpsoConfig,
    random_pair: np.ndarray,
) -> None:
    """One generation l of Algorithm 1 for a batch of robots; updates swarm in place.

    nbr_plans: (B, K, N, 2) the neighbours' global bests of generation l - 1 (padding slots are
    ignored); random_pair: (B, 2, P, N, 2) uniform [0, 1), R1 and R2 of (9b).
    Repairs every particle (when on; it keeps its repaired position), evaluates it, updates
    personal and global bests, then moves the particles by (9) with the inertia weight (17).
    """
    inertia = config.w_max - (config.w_max - config.w_min) * swarm.generation / config.generations
    lower, upper = box(problem)
    generation_batch(
        problem.state,
        problem.nbr_state,
        problem.nbr_weight,
        problem.nbr_offset,
        problem.ref_xy,
        problem.ref_theta,
        problem.mu,
        problem.own_offset,
        problem.gain,
        problem.q,
        problem.r,
        problem.dt_s,
        problem.omega_max_radps,
        np.ascontiguousarray(nbr_plans, dtype=float),
        random_pair,
        inertia,
        config.repair,
        float(config.at_target_m),
        config.reevaluate_bests and swarm.generation > 0,
        config.c1,
        config.c2,
        lower,
        upper,
        config.velocity_clamp * (upper - lower),
        swarm.position,
        swarm.velocity,
        swarm.rollout,
        swarm.best_position,
        swarm.best_rollout,
        swarm.best_cost,
        swarm.best_ok,
        swarm.global_best,
        swarm.global_rollout,
        swarm.global_cost,
        swarm.global_ok,
    )
    swarm.generation += 1


def finish_step(
    problem: StepProblem,
    plan: np.ndarray,
    opening_plan: np.ndarray,
    nbr_plans: np.ndarray,
    generations: int | np.ndarray,
    repaired: np.ndarray,
    cost_history: np.ndarray,
) -> StepResult:
    """The step's answer for plan (B, N, 2), judged against the neighbours' final bests.

    generations: the generations run, or (B,) one count per robot (SQP: its iterations)."""
    nbh: Neighbourhood = neighbourhood(problem, nbr_plans)
    both = np.stack([plan, opening_plan], axis=1)
    residual = np.abs(terminal_lateral_error(problem, nbh, both))
    cost = plan_costs(problem, nbh, plan[:, None])[:, 0]
    return StepResult(
        plan=plan,
        cost=cost,
        generations=np.full(len(plan), generations),
        repaired=repaired,
        terminal_residual=residual[:, 0],
        opening_residual=residual[:, 1],
        cost_history=cost_history,
    )
