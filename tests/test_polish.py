"""The polish of CCPSO's global best: residuals against the SQP's adjoint and central
differences, its answers against SLSQP's, and the swarm it leaves."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from agents.mpc.ccpso import CcpsoSearch
from agents.mpc.polish import polish_plan, residuals
from agents.mpc.problem import neighbourhood, plan_costs, step_problem, terminal_lateral_error
from agents.mpc.solver import robot_rng
from agents.mpc.sqp import (
    cost_and_gradients,
    robot_arrays,
    robot_neighbourhood,
    robot_problem,
    solve_robot,
)
from world.model.scenario_file import default_scenario, scenario_from_dict


def random_box_plans(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return rng.uniform([0.0, -math.pi / 2], [0.5, math.pi / 2], (*shape, 2))


def problems(r: tuple[float, float], seed: int):
    """(one-robot problem, its neighbourhood) pairs across and after the 50 s switch."""
    data = default_scenario().to_dict()
    data["mpc"]["r"] = list(r)
    scenario = scenario_from_dict(data)
    rng = np.random.default_rng(seed)
    for k in (0, 240, 260):
        states = np.asarray(scenario.initial) + rng.normal(0.0, 0.4, (5, 3))
        problem = step_problem(scenario, k, states, tuple(range(5)))
        nbh = neighbourhood(problem, random_box_plans(rng, (5, 2, 10)))
        for b in range(5):
            yield robot_problem(problem, b), robot_neighbourhood(nbh, b), rng


def polish_args(one, one_nbh) -> tuple:
    state, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt = robot_arrays(
        one, one_nbh
    )
    return (state, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt)


@pytest.mark.parametrize("r", [(0.0, 0.0), (0.3, 0.05)])
def test_residuals_give_the_cost_and_the_adjoints_gradients(r: tuple[float, float]) -> None:
    # J = |rho|^2, so 2 A^T rho is the gradient the SQP baseline's adjoint computes another way,
    # and the last lateral row is d e_jy(t_k + T) / du; both also against central differences.
    step = 1e-6
    for one, one_nbh, rng in problems(r, seed=11):
        plan = random_box_plans(rng, (10,))
        out = (np.empty(50), np.empty((50, 20)), np.empty(20))
        cost, lateral = residuals(plan, *polish_args(one, one_nbh), out)
        res, jac, lateral_row = out
        cost_grad, lateral_grad = np.empty_like(plan), np.empty_like(plan)
        adjoint_cost, adjoint_lateral = cost_and_gradients(
            plan, *robot_arrays(one, one_nbh), cost_grad, lateral_grad
        )
        assert cost == pytest.approx(plan_costs(one, one_nbh, plan[None, None])[0, 0], rel=1e-12)
        assert lateral == pytest.approx(adjoint_lateral, abs=1e-12)
        np.testing.assert_allclose(2 * jac.T @ res, cost_grad.ravel(), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(lateral_row, lateral_grad.ravel(), rtol=1e-9, atol=1e-12)
        points = np.repeat(plan.reshape(1, -1), 40, axis=0)
        points[np.arange(20), np.arange(20)] += step
        points[20 + np.arange(20), np.arange(20)] -= step
        laterals = terminal_lateral_error(one, one_nbh, points.reshape(1, 40, 10, 2))[0]
        np.testing.assert_allclose(
            lateral_row, (laterals[:20] - laterals[20:]) / (2 * step), rtol=1e-6, atol=1e-8
        )
        assert adjoint_cost == pytest.approx(cost, rel=1e-12)


def test_reaches_slsqps_constrained_optimum_inside_the_box() -> None:
    # From a random start (harder than the swarm's repaired best it starts from in a run), 100
    # iterations of each: the polish stays in the box and in most problems ends feasible
    # (e_jy = 0) at a cost no worse than SLSQP's (sometimes a better local optimum), and is
    # never far worse.
    rows = []
    for one, one_nbh, rng in problems((0.0, 0.0), seed=5):
        start = random_box_plans(rng, (10,))
        lower, upper = one.bounds
        reference = solve_robot(one, one_nbh, start, 100)
        plan = start.copy()
        polish_plan(plan, *polish_args(one, one_nbh), lower, upper, 100)
        assert np.all(plan >= lower) and np.all(plan <= upper)
        lateral = terminal_lateral_error(one, one_nbh, plan[None, None])[0, 0]
        ours = plan_costs(one, one_nbh, plan[None, None])[0, 0]
        theirs = plan_costs(one, one_nbh, reference.plan[None, None])[0, 0]
        rows.append((abs(lateral) < 1e-6 and ours <= theirs * (1 + 1e-4) + 1e-9, ours / theirs))
    assert sum(good for good, _ in rows) >= 0.8 * len(rows)
    assert max(ratio for _, ratio in rows) < 1.1


def test_a_polished_search_keeps_a_repaired_better_global_best_and_is_deterministic() -> None:
    base = default_scenario()
    scenario = dataclasses.replace(
        base, ccpso=dataclasses.replace(base.ccpso, generations=20, polish_generations=5)
    )
    paper = dataclasses.replace(
        scenario, ccpso=dataclasses.replace(scenario.ccpso, polish_generations=0)
    )
    states = np.asarray(scenario.initial, dtype=float)
    problem = step_problem(scenario, 3, states, tuple(range(5)))
    previous = np.zeros((5, 10, 2))
    previous[..., 0] = 0.2

    fixed = np.broadcast_to([0.2, 0.0], (5, 2, 10, 2)).copy()

    def run(chosen):
        # The neighbours' plans held fixed: each robot's problem is then the same every
        # generation, and the polish must not lose to the swarm alone.
        rngs = [robot_rng(chosen.run.seed, j) for j in range(5)]
        exchange = lambda number, plans: fixed  # noqa: E731
        search = CcpsoSearch(chosen, problem, previous, rngs, exchange)
        search.run()
        return search

    polished, again, plain = run(scenario), run(scenario), run(paper)
    np.testing.assert_array_equal(polished.swarm.global_best, again.swarm.global_best)
    # The same random streams: the first 15 generations are the same; then the polish.
    np.testing.assert_array_equal(polished.history[:, :15], plain.history[:, :15])
    assert np.all(polished.swarm.global_cost <= plain.swarm.global_cost + 1e-12)
    assert np.all(polished.history[:, 15] <= plain.history[:, 14])
    assert np.sum(polished.history[:, 15] < plain.history[:, 14]) >= 3
    assert np.all(polished.swarm.global_ok)


def short_search() -> CcpsoSearch:
    """Five robots' search of 20 generations, the last 5 polished, their neighbours' plans
    held fixed; the same random streams every time."""
    base = default_scenario()
    scenario = dataclasses.replace(
        base, ccpso=dataclasses.replace(base.ccpso, generations=20, polish_generations=5)
    )
    states = np.asarray(scenario.initial, dtype=float)
    problem = step_problem(scenario, 3, states, tuple(range(5)))
    fixed = np.broadcast_to([0.2, 0.0], (5, 2, 10, 2)).copy()
    rngs = [robot_rng(0, j) for j in range(5)]
    return CcpsoSearch(scenario, problem, np.zeros((5, 10, 2)), rngs, lambda number, plans: fixed)


def test_a_stopped_search_answers_polished_and_resumes_as_if_never_stopped() -> None:
    whole, stopped = short_search(), short_search()
    whole.run()
    stopped.run(lambda generation: generation > 6)
    answer = stopped.result()
    assert np.all(answer.cost <= stopped.swarm.global_cost + 1e-12)
    assert np.any(answer.cost < stopped.swarm.global_cost)
    stopped.run()
    np.testing.assert_array_equal(stopped.result().plan, whole.result().plan)


def test_a_stop_foreseen_starts_the_polish_before_it() -> None:
    """Real time: a stop_early that can say the stop is near (the agent's clock) has the last
    polish_generations before the stop polished; a plain one only the last of L (a real-time
    step cut to 16 generations had none, and did not settle)."""

    class Foreseen:  # stops before generation 11, and knows it 5 generations ahead
        def __init__(self, search: CcpsoSearch) -> None:
            self.search = search

        def __call__(self, generation: int) -> bool:
            return generation > 10

        def near_stop(self, generations: int) -> bool:
            return self.search.generations + generations > 10

    plain, foreseen = short_search(), short_search()
    plain.run(lambda generation: generation > 10)
    foreseen.run(Foreseen(foreseen))
    assert not plain.polishing and foreseen.polishing
    # generations 1-5 alike (the same streams), 6-10 polished
    np.testing.assert_array_equal(foreseen.history[:, :5], plain.history[:, :5])
    assert np.all(foreseen.history[:, 5:10] <= plain.history[:, 5:10] + 1e-12)
    assert np.all(foreseen.result().cost <= plain.result().cost + 1e-12)
    assert np.all(foreseen.swarm.global_ok)


def test_an_agents_warm_up_runs_the_polish_without_scipys_linear_algebra() -> None:
    """No kernel calls BLAS or LAPACK, so an agent hides SciPy's linear algebra from numba's
    probe while it loads them, polish included (a fresh interpreter: this one has SciPy)."""
    code = (
        "import sys\n"
        "from agents.runtime.agent import warm_up\n"
        "from world.model.scenario_file import default_scenario\n"
        "assert default_scenario(5).ccpso.polish_generations > 0\n"
        "warm_up(default_scenario(5), 0)\n"
        "print(sorted(m for m in sys.modules if m.startswith('scipy.linalg')))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    )
    assert done.stdout.strip() == "[]"


@pytest.mark.parametrize("optimizer", ["ccpso", "sqp"])
def test_only_a_ccpso_agents_warm_up_hides_scipys_blas(
    optimizer: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SLSQP imports SciPy's linear algebra itself: its agents must find it."""
    from agents.runtime import agent

    probe = "scipy.linalg.cython_blas"
    monkeypatch.delitem(sys.modules, probe, raising=False)
    seen: list[bool] = []
    monkeypatch.setattr(
        agent, "solve_step", lambda *args: seen.append(sys.modules.get(probe, 0) is None)
    )
    scenario = default_scenario(5)
    scenario = dataclasses.replace(
        scenario, mpc=dataclasses.replace(scenario.mpc, optimizer=optimizer)
    )
    agent.warm_up(scenario, 0)
    assert seen == [optimizer == "ccpso"]
    assert probe not in sys.modules or sys.modules[probe] is not None
