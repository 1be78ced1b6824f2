"""The compiled generation's shortcuts against the kernels called one by one."""

from __future__ import annotations

import numpy as np

from agents.mpc.ccpso import init_swarm, kernel_search, run_generation
from agents.mpc.kernels import pso_move
from agents.mpc.problem import neighbourhood, plan_costs, step_problem
from agents.mpc.repair import repair_plans
from agents.mpc.solver import robot_rng
from world.model.scenario_file import default_scenario


def test_repeated_neighbour_plans_give_the_bits_of_a_full_generation() -> None:
    """A row whose neighbours' plans repeat keeps its neighbourhood and its bests' costs: the
    swarm must still equal, bit for bit, the one where every generation rebuilds the
    neighbourhood, repairs, and re-costs the bests from scratch (numpy order, one by one).
    Rows 0 and 3 repeat in most generations, the others change, a -0.0 stands for a 0.0 once."""
    scenario = default_scenario()
    config = scenario.ccpso
    rng = np.random.default_rng(5)
    states = np.array(scenario.initial) + rng.normal(scale=0.3, size=(5, 3))
    problem = step_problem(scenario, 120, states, tuple(range(5)))
    uniform = np.stack([robot_rng(4, j).random((50, 10, 2)) for j in range(5)])
    fused = init_swarm(problem, uniform, None)
    steps = init_swarm(problem, uniform, None)
    lower, upper = problem.bounds
    nbr_plans = rng.random((5, 2, 10, 2)) * (upper - lower) + lower
    for generation in range(6):
        fresh = rng.random((5, 2, 10, 2)) * (upper - lower) + lower
        kept = {2: [3], 3: [0, 2, 3]}.get(generation, [0, 3])
        changed = [b for b in range(5) if b not in kept]
        nbr_plans[changed] = fresh[changed]
        if generation == 2:
            nbr_plans[2, 0, 0, 0] = 0.0
        if generation == 3:  # the same value, another sign: another input
            nbr_plans[2, 0, 0, 0] = -0.0
        pair = rng.random((5, 2, 50, 10, 2))
        run_generation(problem, fused, nbr_plans.copy(), config, pair)

        nbh = neighbourhood(problem, nbr_plans)
        repaired = repair_plans(
            problem.state,
            steps.position,
            nbh.desired[:, -1],
            problem.dt_s,
            problem.omega_max_radps,
            at_target_m=config.at_target_m,
        )
        steps.position[:] = repaired.plans
        cost = plan_costs(problem, nbh, steps.position)
        if generation > 0:
            steps.best_cost[:] = plan_costs(problem, nbh, steps.best_position)
            steps.global_cost[:] = plan_costs(problem, nbh, steps.global_best[:, None])[:, 0]
        inertia = config.w_max - (config.w_max - config.w_min) * generation / config.generations
        pso_move(
            steps.kernel_arrays, cost, repaired.ok, pair, inertia, kernel_search(problem, config)
        )
        for name in ("position", "velocity", "best_position", "best_cost", "best_ok"):
            np.testing.assert_array_equal(getattr(fused, name), getattr(steps, name), err_msg=name)
        for name in ("global_best", "global_cost", "global_ok"):
            np.testing.assert_array_equal(getattr(fused, name), getattr(steps, name), err_msg=name)
