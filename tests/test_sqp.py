"""The SQP baseline: the shared cost and its gradients, a known optimum, bounds, residual, loop."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import fields

import numpy as np
import pytest

from agents.inprocess import batch_exchange, run_inprocess
from agents.mpc.problem import neighbourhood, plan_costs, step_problem, terminal_lateral_error
from agents.mpc.solver import shifted_plan, solve_step
from agents.mpc.sqp import (
    FEASIBLE_TOL,
    MAX_ITERATIONS,
    _openblas_thread_controls,
    cost_and_gradients,
    one_blas_thread,
    robot_arrays,
    robot_neighbourhood,
    robot_problem,
)
from world.model.record import RunRecord
from world.model.scenario import Scenario
from world.model.scenario_file import default_scenario, scenario_from_dict, with_overrides


def scenario_with(**tables: dict[str, object]) -> Scenario:
    data = default_scenario().to_dict()
    for table, values in tables.items():
        data[table].update(values)
    return scenario_from_dict(data)


def random_box_plans(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return rng.uniform([0.0, -math.pi / 2], [0.5, math.pi / 2], (*shape, 2))


@pytest.mark.parametrize("r", [(0.0, 0.0), (0.3, 0.05)])
def test_value_and_gradients_match_the_shared_cost_and_its_central_differences(
    r: tuple[float, float],
) -> None:
    scenario = scenario_with(mpc={"r": list(r)})
    rng = np.random.default_rng(7)
    robots = tuple(range(5))
    step = 1e-6
    for k in (0, 240, 260):  # t = 48 s and 52 s: horizons across and after the switch
        states = np.asarray(scenario.initial) + rng.normal(0.0, 0.4, (5, 3))
        problem = step_problem(scenario, k, states, robots)
        nbh = neighbourhood(problem, random_box_plans(rng, (5, 2, 10)))
        for b in robots:
            one, one_nbh = robot_problem(problem, b), robot_neighbourhood(nbh, b)
            plan = random_box_plans(rng, (10,))
            cost_grad, lateral_grad = np.empty_like(plan), np.empty_like(plan)
            cost, lateral = cost_and_gradients(
                plan, *robot_arrays(one, one_nbh), cost_grad, lateral_grad
            )
            assert cost == pytest.approx(plan_costs(one, one_nbh, plan[None, None])[0, 0], 1e-12)
            assert lateral == pytest.approx(
                terminal_lateral_error(one, one_nbh, plan[None, None])[0, 0], abs=1e-12
            )
            # Central differences of agents.problem's functions, entry by entry.
            points = np.repeat(plan.reshape(1, -1), 40, axis=0)
            points[np.arange(20), np.arange(20)] += step
            points[20 + np.arange(20), np.arange(20)] -= step
            points = points.reshape(1, 40, 10, 2)
            costs = plan_costs(one, one_nbh, points)[0]
            laterals = terminal_lateral_error(one, one_nbh, points)[0]
            np.testing.assert_allclose(
                cost_grad.ravel(), (costs[:20] - costs[20:]) / (2 * step), rtol=1e-6, atol=1e-8
            )
            np.testing.assert_allclose(
                lateral_grad.ravel(),
                (laterals[:20] - laterals[20:]) / (2 * step),
                rtol=1e-6,
                atol=1e-8,
            )


def test_finds_the_known_optimum_when_the_formation_is_already_held() -> None:
    # Robots on the pentagon around the reference, heading along it; neighbours exchange the
    # reference's own motion (0.1 m/s straight). Then u_j = (0.1, 0) gives e = 0 all along the
    # horizon, so J = 0 is the optimum, and SLSQP must find it from a random start.
    scenario = default_scenario()
    offsets = np.asarray(scenario.formation[0].offsets)
    states = np.column_stack([offsets, np.zeros(5)])
    problem = step_problem(scenario, 0, states, tuple(range(5)))
    cruise = np.broadcast_to([0.1, 0.0], (5, 2, 10, 2)).copy()

    def exchange(number: int, plans: np.ndarray) -> np.ndarray:
        return cruise

    start = random_box_plans(np.random.default_rng(3), (5, 10))
    result = solve_step(scenario, problem, start, [], exchange, optimizer="sqp")
    np.testing.assert_allclose(result.plan[..., 0], 0.1, atol=2e-3)
    np.testing.assert_allclose(result.plan[..., 1], 0.0, atol=2e-2)
    assert np.all(result.cost < 1e-6)
    assert np.all(result.terminal_residual < 1e-5)
    assert result.repaired.all()


def test_one_batch_equals_one_robot_at_a_time() -> None:
    scenario = default_scenario()
    rng = np.random.default_rng(11)
    states = np.asarray(scenario.initial) + rng.normal(0.0, 0.2, (5, 3))
    previous = random_box_plans(rng, (5, 10))
    nbr_index, nbr_weight = scenario.neighbor_table()
    exchange = batch_exchange(nbr_index, nbr_weight)
    problem = step_problem(scenario, 3, states, tuple(range(5)))
    batch = solve_step(scenario, problem, previous, [], exchange, optimizer="sqp")
    opening_nbr = exchange(0, shifted_plan(previous))
    final_nbr = exchange(1, batch.plan)
    for j in range(5):
        answers = [opening_nbr[j : j + 1], final_nbr[j : j + 1]]

        def agent_exchange(number: int, plans: np.ndarray, answers=answers) -> np.ndarray:
            return answers[number]

        problem = step_problem(scenario, 3, states, (j,))
        alone = solve_step(
            scenario, problem, previous[j : j + 1], [], agent_exchange, optimizer="sqp"
        )
        np.testing.assert_array_equal(alone.plan[0], batch.plan[j])
        np.testing.assert_array_equal(alone.terminal_residual[0], batch.terminal_residual[j])


def test_plugs_into_the_closed_loop_with_bounded_inputs_and_reported_residual() -> None:
    scenario = scenario_with(run={"duration_s": 4.0}, mpc={"optimizer": "sqp"})
    record = run_inprocess(scenario)
    steps, v_max, omega_max = scenario.step_count, 0.5, math.pi / 2
    # The same record format as the CCPSO's.
    ccpso = run_inprocess(
        scenario_with(run={"duration_s": 0.4}, ccpso={"particles": 5, "generations": 4})
    )
    for f in fields(RunRecord):
        ours, theirs = np.asarray(getattr(record, f.name)), np.asarray(getattr(ccpso, f.name))
        assert (ours.ndim, ours.dtype.kind) == (theirs.ndim, theirs.dtype.kind), f.name
    assert record.cost_history.shape == (steps, 5, scenario.ccpso.generations)
    # Bounds, exactly, on every applied input and every plan.
    for u in (record.inputs, record.plans):
        assert np.all(u[..., 0] >= 0.0) and np.all(u[..., 0] <= v_max)
        assert np.all(np.abs(u[..., 1]) <= omega_max)
    assert np.all((record.generations >= 1) & (record.generations <= MAX_ITERATIONS))
    # cost_history: an entry per major iteration SciPy reports (at most one per iteration
    # counted, at most its width), then NaN.
    filled = np.isfinite(record.cost_history).sum(axis=-1)
    assert np.all(filled >= 1)
    assert np.all(filled <= np.minimum(record.generations, scenario.ccpso.generations))
    prefix = np.arange(scenario.ccpso.generations) < filled[..., None]
    np.testing.assert_array_equal(np.isfinite(record.cost_history), prefix)
    # The terminal residual, recomputed from the record: against the neighbours' final plans,
    # and (for the repaired flag) against the opening plans each robot solved with.
    nbr_index, nbr_weight = scenario.neighbor_table()
    exchange = batch_exchange(nbr_index, nbr_weight)
    robots = tuple(range(5))
    for k in range(steps):
        problem = step_problem(scenario, k, record.states[k], robots)
        plans = record.plans[k][:, None]
        final = terminal_lateral_error(
            problem, neighbourhood(problem, exchange(1, record.plans[k])), plans
        )
        np.testing.assert_allclose(record.terminal_residual[k], np.abs(final[:, 0]), atol=1e-12)
        previous = record.plans[k - 1] if k > 0 else np.zeros_like(record.plans[0])
        opening_nbh = neighbourhood(problem, exchange(0, shifted_plan(previous)))
        solved = np.abs(terminal_lateral_error(problem, opening_nbh, plans)[:, 0])
        np.testing.assert_array_equal(record.repaired[k], solved <= FEASIBLE_TOL)
    assert record.repaired.mean() > 0.8  # 0.86 here: the transient from the start is hardest
    assert record.error[-1] < record.error[0]


def test_slsqp_runs_on_one_blas_thread_and_the_count_is_restored() -> None:
    controls = _openblas_thread_controls()
    if not controls:
        pytest.skip("no OpenBLAS in this process")
    before = [get() for get, _ in controls]
    with one_blas_thread():
        assert [get() for get, _ in controls] == [1] * len(controls)
    assert [get() for get, _ in controls] == before


def test_two_exchanges_over_zenoh_equal_in_process_and_judge_against_the_second(
    tmp_path, processes
) -> None:
    from helpers import assert_same_record, finish

    args = ("--robots", "3", "--duration", "2", "--optimizer", "sqp", "--no-save")
    out = tmp_path / "run.npz"
    code, _, stderr = finish(
        processes.launch(*args, "--set", "mpc.sqp_exchanges=2", "--out", str(out)), timeout_s=120
    )
    assert code == 0, stderr[-2000:]
    base = with_overrides(default_scenario(3), duration_s=2.0, optimizer="sqp")
    two = run_inprocess(with_overrides(base, settings=["mpc.sqp_exchanges=2"]))
    assert_same_record(RunRecord.load(out), two)
    one = run_inprocess(base)
    # The second round starts from the first's answers: more iterations in all, another plan.
    assert two.generations.sum() > one.generations.sum()
    assert not np.array_equal(two.plans, one.plans)


def test_an_sqp_agent_warms_up_its_solver_before_the_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """Unwarmed, a real-time SQP agent's first steps (SciPy's and the oracle's loading) missed
    their deadlines until the world left every robot out."""
    from agents.runtime import agent

    calls: list[tuple[str, int]] = []
    monkeypatch.setattr(
        agent,
        "solve_step",
        lambda scenario, *args: calls.append((scenario.mpc.optimizer, scenario.mpc.sqp_exchanges)),
    )
    scenario = default_scenario(5)
    scenario = dataclasses.replace(
        scenario, mpc=dataclasses.replace(scenario.mpc, optimizer="sqp", sqp_exchanges=2)
    )
    agent.warm_up(scenario, 0)
    assert calls == [("sqp", 1)]
