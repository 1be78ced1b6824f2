"""The CasADi references (agents.mpc.central): the joint optimum, exact best responses, Nash gap.

The CasADi model is an independent implementation of cost (5): it is held to the compiled
kernels (values) and to agents.sqp's adjoint (gradients); the closed loop is held to SPEC's
independently measured figures.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("casadi")

from agents.inprocess import run_inprocess
from agents.mpc import central
from agents.mpc.problem import neighbourhood, plan_costs, step_problem
from agents.mpc.sqp import cost_and_gradients, robot_arrays, robot_neighbourhood, robot_problem
from world.model.scenario import RunConfig, Scenario
from world.model.scenario_file import with_overrides


def _random_step(seed: int = 3, k: int = 40):
    scenario = Scenario()
    rng = np.random.default_rng(seed)
    states = np.array(scenario.initial) + rng.normal(0, 0.3, (scenario.robot_count, 3))
    robots = tuple(range(scenario.robot_count))
    problem = step_problem(scenario, k, states, robots)
    lower, upper = problem.bounds
    plans = lower + rng.random((scenario.robot_count, scenario.mpc.horizon_steps, 2)) * (
        upper - lower
    )
    return scenario, problem, plans


def _neighbour_plans(scenario, plans):
    index, weight = scenario.neighbor_table()
    return np.where(weight[..., None, None] > 0, plans[index], 0.0)


def test_joint_objective_is_the_sum_of_the_robots_costs():
    scenario, problem, plans = _random_step()
    nbh = neighbourhood(problem, _neighbour_plans(scenario, plans))
    expected = plan_costs(problem, nbh, plans[:, None])[:, 0].sum()
    assert central.joint_objective(scenario, problem, plans) == pytest.approx(expected, rel=1e-10)


def test_robot_model_matches_kernels_and_adjoint_gradient():
    scenario, problem, plans = _random_step(seed=5)
    nbh = neighbourhood(problem, _neighbour_plans(scenario, plans))
    for b in (0, 1):
        evaluate = central.robot_cost_function(problem, nbh, b)
        cost, e_y, grad = evaluate(plans[b])
        sub, sub_nbh = robot_problem(problem, b), robot_neighbourhood(nbh, b)
        g_cost = np.empty_like(plans[b])
        g_lat = np.empty_like(plans[b])
        ref_cost, ref_lat = cost_and_gradients(plans[b], *robot_arrays(sub, sub_nbh), g_cost, g_lat)
        assert cost == pytest.approx(ref_cost, rel=1e-10)
        assert e_y == pytest.approx(ref_lat, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(grad, g_cost, rtol=1e-7, atol=1e-10)
        # and central differences of the kernels' cost, a third computation
        h = 1e-6
        for m, d in ((0, 0), (4, 1), (9, 0), (9, 1)):
            up, down = plans[b].copy(), plans[b].copy()
            up[m, d] += h
            down[m, d] -= h
            fd = (
                plan_costs(sub, sub_nbh, up[None, None])[0, 0]
                - plan_costs(sub, sub_nbh, down[None, None])[0, 0]
            ) / (2 * h)
            assert grad[m, d] == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_best_response_has_zero_gap_and_a_random_plan_a_positive_one():
    scenario, problem, plans = _random_step(seed=7)
    nbr = _neighbour_plans(scenario, plans)
    first = central.nash_gap(problem, plans, nbr)
    assert np.all(first["gap"] > 1e-4)  # random plans are far from a best response
    again = central.nash_gap(problem, first["best_plans"], nbr)
    assert np.all(np.abs(again["gap"]) < 1e-7)
    # the best response meets e_jy(t_k + T) = 0
    nbh = neighbourhood(problem, nbr)
    for b in range(len(plans)):
        _, e_y, _ = central.robot_cost_function(problem, nbh, b)(first["best_plans"][b])
        assert abs(e_y) < 1e-6


@pytest.mark.parametrize(("optimizer", "expected"), [("central-free", 2.286), ("central", 2.326)])
def test_centralised_closed_loop_matches_spec(optimizer, expected):
    record = run_inprocess(with_overrides(Scenario(), optimizer=optimizer))
    assert float(record.E_T) == pytest.approx(expected, abs=1.5e-3)
    assert record.error[450:490].max() < 1e-5  # settled, 90-98 s (the reference ends at 100 s)
    assert np.all(record.repaired)  # every step converged


def test_exact_distributed_two_exchanges_settles_and_one_cycles():
    short = dataclasses.replace(Scenario(), run=RunConfig(duration_s=30.0))
    two = run_inprocess(with_overrides(short, optimizer="exact"))
    one = run_inprocess(with_overrides(short, optimizer="exact-1"))
    window = slice(100, 141)  # 20-28 s
    assert two.error[window].max() < 1e-3
    assert one.error[window].mean() > 3e-3
    assert float(two.E_T) < float(one.E_T)


def test_the_exact_reference_over_zenoh_equals_in_process(tmp_path, processes) -> None:
    from helpers import assert_same_record, finish

    from world.model.record import RunRecord
    from world.model.scenario_file import default_scenario

    out = tmp_path / "run.npz"
    args = ("--robots", "3", "--duration", "2", "--optimizer", "exact", "--no-save")
    code, _, stderr = finish(processes.launch(*args, "--out", str(out)), timeout_s=120)
    assert code == 0, stderr[-2000:]
    expected = run_inprocess(with_overrides(default_scenario(3), duration_s=2.0, optimizer="exact"))
    assert_same_record(RunRecord.load(out), expected)
