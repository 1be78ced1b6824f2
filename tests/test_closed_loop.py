"""The in-process closed loop: determinism, a record anyone can recompute, kernels = reference."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_same_record, small_scenario

from agents.inprocess import run_inprocess
from agents.mpc.ccpso import init_swarm, kernel_search, run_generation
from agents.mpc.kernels import pso_move
from agents.mpc.problem import (
    neighbourhood,
    neighbourhood_numpy,
    plan_costs,
    plan_costs_numpy,
    step_problem,
)
from agents.mpc.repair import repair_plans
from agents.mpc.solver import robot_rng
from world.model.errors import error_norm, performance_index, robot_errors
from world.model.record import RunRecord
from world.model.scenario_file import default_scenario, scenario_from_dict


def test_same_seed_gives_bit_identical_records() -> None:
    scenario = small_scenario()
    first = run_inprocess(scenario)
    second = run_inprocess(scenario)
    assert_same_record(first, second)  # but for wall times: the fields that are not deterministic


def test_another_seed_gives_another_run() -> None:
    scenario = small_scenario()
    other = scenario_from_dict(
        {**scenario.to_dict(), "run": {**scenario.to_dict()["run"], "seed": 1}}
    )
    assert not np.array_equal(run_inprocess(scenario).states, run_inprocess(other).states)


def test_record_round_trips_and_recomputes_from_states_reference_and_scenario(
    tmp_path: Path,
) -> None:
    record = run_inprocess(small_scenario(robots=5, duration_s=3.0))
    path = tmp_path / "run.npz"
    record.save(path)
    loaded = RunRecord.load(path)
    scenario = loaded.resolved_scenario()
    steps = scenario.step_count
    assert loaded.states.shape == (steps + 1, 5, 3)
    assert loaded.plans.shape == (steps, 5, scenario.mpc.horizon_steps, 2)
    # Recompute e(t) and E_T with nothing but states, reference and the scenario's JSON.
    t = np.arange(steps + 1) * scenario.run.dt_s
    index, weight = scenario.neighbor_table()
    errors = robot_errors(
        loaded.states, scenario.offsets_at(t), loaded.reference, index, weight, scenario.mu
    )
    error = error_norm(errors, np.array(scenario.mpc.q))
    np.testing.assert_allclose(error, loaded.error, rtol=1e-12)
    assert performance_index(error, scenario.run.dt_s) == pytest.approx(float(loaded.E_T))
    np.testing.assert_array_equal(loaded.inputs, loaded.plans[:, :, 0])
    v, omega = loaded.inputs[..., 0], loaded.inputs[..., 1]
    assert v.min() >= 0 and v.max() <= scenario.model.v_max_mps
    assert np.abs(omega).max() <= scenario.model.omega_max_radps


def test_compiled_cost_and_neighbourhood_match_the_vectorised_reference() -> None:
    scenario = default_scenario()
    rng = np.random.default_rng(5)
    states = np.array(scenario.initial) + rng.normal(scale=0.3, size=(5, 3))
    problem = step_problem(scenario, 240, states, tuple(range(5)))  # straddles the switch at 50 s
    rngs = [robot_rng(0, j) for j in range(5)]
    uniform = np.stack([g.random((50, 10, 2)) for g in rngs])
    swarm = init_swarm(problem, uniform, None)
    nbr_plans = np.stack([swarm.position[:, 1], swarm.position[:, 2]], axis=1)
    fast, slow = neighbourhood(problem, nbr_plans), neighbourhood_numpy(problem, nbr_plans)
    np.testing.assert_allclose(fast.desired, slow.desired, atol=1e-12)
    np.testing.assert_allclose(fast.nbr_theta, slow.nbr_theta, atol=1e-12)
    np.testing.assert_allclose(
        plan_costs(problem, fast, swarm.position),
        plan_costs_numpy(problem, slow, swarm.position),
        rtol=1e-11,
    )


def test_sparse_graph_with_padding_runs() -> None:
    data = small_scenario(robots=4).to_dict()
    data["robots"]["neighbors"] = [[1], [0, 2, 3], [1], [1]]
    record = run_inprocess(scenario_from_dict(data))
    assert np.all(np.isfinite(record.states))


@pytest.mark.parametrize("repair", [True, False])
def test_one_call_generation_equals_the_kernels_one_by_one(repair: bool) -> None:
    """run_generation (one compiled call: each repaired plan's rollout redone only from the
    first omega the repair changed, the bests' rollouts kept) gives the bits of neighbourhood,
    repair_plans, plan_costs from fresh rollouts, re-costing the bests from scratch and the PSO
    move, called one after the other."""
    scenario = default_scenario()
    config = dataclasses.replace(scenario.ccpso, repair=repair)
    rng = np.random.default_rng(3)
    states = np.array(scenario.initial) + rng.normal(scale=0.3, size=(5, 3))
    problem = step_problem(scenario, 240, states, tuple(range(5)))
    uniform = np.stack([robot_rng(2, j).random((50, 10, 2)) for j in range(5)])
    fused = init_swarm(problem, uniform, None)
    steps = init_swarm(problem, uniform, None)
    lower, upper = problem.bounds
    for generation in range(4):
        nbr_plans = rng.random((5, 2, 10, 2)) * (upper - lower) + lower
        pair = rng.random((5, 2, 50, 10, 2))
        run_generation(problem, fused, nbr_plans, config, pair)

        nbh = neighbourhood(problem, nbr_plans)
        ok = np.zeros((5, 50), dtype=bool)
        if repair:
            repaired = repair_plans(
                problem.state,
                steps.position,
                nbh.desired[:, -1],
                problem.dt_s,
                problem.omega_max_radps,
                at_target_m=config.at_target_m,
            )
            steps.position[:] = repaired.plans
            ok = repaired.ok
        cost = plan_costs(problem, nbh, steps.position)
        if generation > 0:
            steps.best_cost[:] = plan_costs(problem, nbh, steps.best_position)
            steps.global_cost[:] = plan_costs(problem, nbh, steps.global_best[:, None])[:, 0]
        inertia = config.w_max - (config.w_max - config.w_min) * generation / config.generations
        pso_move(
            steps.kernel_arrays,  # its rollouts are placeholders: this path re-rolls every plan
            cost,
            ok,
            pair,
            inertia,
            kernel_search(problem, config),
        )
        for name in ("position", "velocity", "best_position", "best_cost", "best_ok"):
            np.testing.assert_array_equal(getattr(fused, name), getattr(steps, name), err_msg=name)
        for name in ("global_best", "global_cost", "global_ok"):
            np.testing.assert_array_equal(getattr(fused, name), getattr(steps, name), err_msg=name)
