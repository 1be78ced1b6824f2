"""CCPSO (Algorithm 1, (9), (17)): one swarm per robot, batched over robots.

The optimiser is transport-agnostic: `run_generation` takes a robot's step problem, its swarm
and its neighbours' global bests of the previous generation, and returns the swarm of the next
generation, whose global best is what the robot publishes. The in-process loop calls it with all
robots in one batch; an agent process with its own robot only.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agents.mpc.kernels import (
    KernelSearch,
    KernelSwarm,
    generation_batch,
    kernel_work,
    rollout_batch,
)
from agents.mpc.polish import polish_batch
from agents.mpc.problem import StepProblem, finish_step, neighbourhood
from agents.mpc.solver import Exchange, StepTiming, shifted_plan
from agents.mpc.streams import draw_uniform, store_stream_states, stream_states
from world.model.scenario import CcpsoConfig, Scenario
from world.model.steps import StepResult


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

    @functools.cached_property
    def kernel_arrays(self) -> tuple:
        """The arrays the compiled generation updates in place (never rebound): a KernelSwarm
        as a plain tuple."""
        return tuple(
            KernelSwarm(
                self.position,
                self.velocity,
                self.rollout,
                self.best_position,
                self.best_rollout,
                self.best_cost,
                self.best_ok,
                self.global_best,
                self.global_rollout,
                self.global_cost,
                self.global_ok,
            )
        )

    def kernel_work(self, width: int) -> tuple:
        """The compiled generation's work arrays for this swarm (a KernelWork for K = width
        neighbour slots), allocated on its first generation rather than on every one."""
        work = self.__dict__.get("_kernel_work")
        if work is None or work[1].shape[1] != width:
            batch, particles, steps = self.position.shape[:3]
            work = self.__dict__["_kernel_work"] = kernel_work(batch, particles, width, steps)
        return work


def kernel_search(problem: StepProblem, config: CcpsoConfig) -> tuple:
    """CCPSO's settings and the problem's box as the compiled generation takes them: a
    KernelSearch as a plain tuple."""
    lower, upper = problem.bounds
    reach = config.velocity_clamp * (upper - lower)
    return tuple(
        KernelSearch(
            config.repair, float(config.at_target_m), config.c1, config.c2, lower, upper, reach
        )
    )


def init_swarm(problem: StepProblem, uniform: np.ndarray, warm_plan: np.ndarray | None) -> Swarm:
    """Particles uniform in the box (uniform: (B, P, N, 2) in [0, 1)), velocities zero.

    warm_plan: (B, N, 2) or None; when given it replaces particle 0 (the MPC warm start).
    """
    lower, upper = problem.bounds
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
    search: tuple | None = None,
) -> None:
    """One generation l of Algorithm 1 for a batch of robots; updates swarm in place.

    nbr_plans: (B, K, N, 2) the neighbours' global bests of generation l - 1 (padding slots are
    ignored); random_pair: (B, 2, P, N, 2) uniform [0, 1), R1 and R2 of (9b).
    Repairs every particle (when on; it keeps its repaired position), evaluates it, updates
    personal and global bests, then moves the particles by (9) with the inertia weight (17).
    search: kernel_search(problem, config), when the caller keeps it for the step.
    """
    inertia = config.w_max - (config.w_max - config.w_min) * swarm.generation / config.generations
    generation_batch(
        problem.kernel_arrays,
        search or kernel_search(problem, config),
        swarm.kernel_arrays,
        np.ascontiguousarray(nbr_plans, dtype=float),
        random_pair,
        inertia,
        config.reevaluate_bests and swarm.generation > 0,
        swarm.kernel_work(nbr_plans.shape[1]),
    )
    swarm.generation += 1


class CcpsoSearch:
    """One control step's CCPSO search for a batch of robots (a StepSolver): it can be stopped,
    asked for its answer and resumed; an agent in real time reports the best so far before its
    deadline, then goes on refining while the tick is still ahead (the generations of one
    search, split into parts, are the generations of one uninterrupted search).
    """

    def __init__(
        self,
        scenario: Scenario,
        problem: StepProblem,
        previous_plans: np.ndarray,
        rngs: list[np.random.Generator],
        exchange: Exchange,
        timing: StepTiming | None = None,
    ) -> None:
        self.started = time.perf_counter()
        self.config = scenario.ccpso
        self.nash_gap = scenario.mpc.nash_gap
        self.problem, self.rngs, self.exchange, self.timing = problem, rngs, exchange, timing
        particles, steps = self.config.particles, problem.horizon_steps
        self.opening = shifted_plan(previous_plans)
        uniform = np.stack([rng.random((particles, steps, 2)) for rng in rngs])
        self.swarm = init_swarm(problem, uniform, self.opening if self.config.warm_start else None)
        self.nbr_plans = exchange(0, self.opening)
        self.history = np.full((len(rngs), self.config.generations), np.nan)
        # R1, R2 of (9b), drawn per generation in compiled code from the robots' streams
        self.pair = np.empty((len(rngs), 2, particles, steps, 2))
        self.streams = stream_states(rngs)
        self.kernel_search = kernel_search(problem, self.config)
        # (generations run, (plan, ok)) of the answer polished at the last early stop
        self.stop_answer: tuple[int, tuple[np.ndarray, np.ndarray]] | None = None
        # from the first polished generation on, every one is (the last P of L, or of a
        # real-time search, those before its stop)
        self.polishing = False

    @property
    def generations(self) -> int:
        """Generations run so far."""
        return self.swarm.generation

    @property
    def complete(self) -> bool:
        """All L generations run."""
        return self.swarm.generation >= self.config.generations

    def run(self, stop_early: Callable[[int], bool] | None = None) -> None:
        """Run generations until all L are done or stop_early(l) says True; it is asked before
        each generation l >= 2 (the anytime property: every global best is a repaired plan).
        A stopped search answers with its global best polished once against the neighbours'
        latest bests (a copy: going on is the search run through). A stop_early with
        near_stop(n) (real time) has the polish start as the stop it foresees comes within
        polish_generations, or as many generations as the swarm has run, if fewer
        (docs/decisions.md, "The polish before a real-time stop")."""
        swarm, pair, streams = self.swarm, self.pair, self.streams
        config = self.config
        near_stop = getattr(stop_early, "near_stop", None)
        try:
            for generation in range(swarm.generation + 1, self.config.generations + 1):
                if stop_early is not None and generation > 1 and stop_early(generation):
                    if self.config.polish_generations > 0:
                        self.stop_answer = (swarm.generation, self.polished_copy())
                    break
                draw_uniform(streams, pair)
                run_generation(
                    self.problem, swarm, self.nbr_plans, self.config, pair, self.kernel_search
                )
                if config.polish_generations > 0 and not self.polishing:
                    self.polishing = (
                        generation > config.generations - config.polish_generations
                        or (
                            near_stop is not None
                            and near_stop(min(config.polish_generations, generation))
                        )
                    )
                if self.polishing:
                    self.polish()
                self.history[:, generation - 1] = swarm.global_cost
                self.nbr_plans = self.exchange(generation, swarm.global_best)
        finally:
            store_stream_states(self.rngs, streams)

    def polished_copy(self) -> tuple[np.ndarray, np.ndarray]:
        """The global bests polished once, the swarm left as it is: (plans (B, N, 2), ok (B,))."""
        swarm = self.swarm
        best = (
            swarm.global_best.copy(),
            swarm.global_rollout.copy(),
            swarm.global_cost.copy(),
            swarm.global_ok.copy(),
        )
        nbh = neighbourhood(self.problem, self.nbr_plans)
        polish_batch(
            self.problem.kernel_arrays,
            self.kernel_search,
            (*swarm.kernel_arrays[:7], *best),
            nbh.desired,
            nbh.nbr_theta,
            self.config.polish_iterations,
        )
        return best[0], best[3]

    def polish(self) -> None:
        """Polish each robot's global best against the neighbours' bests this generation saw:
        the swarm alone cannot resolve the cost's flat omega directions, and the global bests
        it exchanges then cycle from step to step (docs/decisions.md). The neighbourhood is the
        one the generation just computed (the kernel's work keeps it)."""
        work = self.swarm.kernel_work(self.nbr_plans.shape[1])
        polish_batch(
            self.problem.kernel_arrays,
            self.kernel_search,
            self.swarm.kernel_arrays,
            work[0],
            work[1],
            self.config.polish_iterations,
        )

    def result(self) -> StepResult:
        """The step's answer so far (copies: resuming the search does not change it)."""
        swarm = self.swarm
        plan, ok = swarm.global_best.copy(), swarm.global_ok.copy()
        if self.stop_answer is not None and self.stop_answer[0] == swarm.generation:
            plan, ok = (array.copy() for array in self.stop_answer[1])
        result = finish_step(
            self.problem,
            plan,
            self.opening,
            self.nbr_plans,
            swarm.generation,
            ok,
            self.history.copy(),
            nash_gap=self.nash_gap,
        )
        if self.timing is not None:
            self.timing.compute_s = time.perf_counter() - self.started
        return result
