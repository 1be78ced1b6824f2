"""Reference controllers with CasADi + IPOPT: the joint optimum and the game's equilibrium.

* The centralised NMPC (SPEC, "The centralised reference"): each step one joint problem over
  all robots' input sequences (M N 2 variables, single shooting with the Euler prediction from
  the true states), minimising sum_j J_j of cost (5) where the neighbours' predictions inside
  J_j come from the same joint variables; the same bounds; optionally e_jy(t_k + T) = 0 for every
  robot. Warm start: the previous solution shifted by one (last input repeated), step 0 from
  v = v_max / 2, omega = 0. IPOPT to tol 1e-8.
* The exact distributed reference: each robot solves its own problem (6) exactly with IPOPT
  against its neighbours' latest plans; `exchanges` Jacobi rounds per step (all robots solve
  simultaneously against the previous round's plans; round 0 is the shifted previous plans).
* `nash_gap`: how much a robot could still gain alone, its cost with its plan minus the cost of
  its exact best response to its neighbours' final plans, both through agents.problem.plan_costs.

CasADi is imported inside the functions: the package works without it (pip install casadi).
Each NLP is built once per structure (robot count, horizon, graph, weights, bounds) and cached;
the per-step data (states, reference samples, offsets) are its parameters.

As StepSolvers (agents.mpc.solver): `mpc.optimizer = "central"` (with the terminal constraint)
or `"central-free"` solve the joint problem, in one process only (every robot in one batch);
`"exact"` (two exchanges) and `"exact-1"` (one) are the distributed reference, in one process or
over Zenoh. CasADi comes with `pip install -e '.[optimum]'`.
"""

from __future__ import annotations

import functools

import numpy as np

from agents.mpc.problem import (
    Neighbourhood,
    StepProblem,
    neighbourhood,
    plan_costs,
)
from agents.mpc.solver import OneShotSearch, StopEarly, shifted_plan
from world.model.scenario import Scenario

IPOPT_TOL = 1e-8
MAX_ITER = 500
FEASIBLE_TOL = 1e-6


def _ipopt_options() -> dict:
    return {
        "ipopt.tol": IPOPT_TOL,
        "ipopt.print_level": 0,
        "ipopt.max_iter": MAX_ITER,
        "ipopt.sb": "yes",
        "print_time": False,
    }


def _wrap(ca, angle):
    """(-pi, pi] wrap, smooth away from +-pi (its derivative is 1, as the kernels assume)."""
    return ca.atan2(ca.sin(angle), ca.cos(angle))


def _rollout(ca, state, plan, dt):
    """Euler rollout of plan (N x 2 symbolic) from state (3,): lists x, y, theta (N + 1)."""
    x, y, th = [state[0]], [state[1]], [state[2]]
    for m in range(plan.shape[0]):
        v, w = plan[m, 0], plan[m, 1]
        x.append(x[m] + v * ca.cos(th[m]) * dt)
        y.append(y[m] + v * ca.sin(th[m]) * dt)
        th.append(th[m] + w * dt)
    return x, y, th


def _robot_cost(ca, x, y, th, plan, desired_x, desired_y, nbr_th, nbr_w, ref_th, mu, q, r, dt):
    """J_j (5) and e_jy(t_k + T) from symbolic rollouts, the arithmetic of kernels._cost."""
    steps = plan.shape[0]
    gain = mu + sum(nbr_w)
    total = 0
    e_x = e_y = e_th = 0
    for m in range(1, steps + 1):
        z_x = gain * (desired_x[m] - x[m])
        z_y = gain * (desired_y[m] - y[m])
        e_th = mu * _wrap(ca, ref_th[m] - th[m])
        for k, w in enumerate(nbr_w):
            e_th = e_th + w * _wrap(ca, nbr_th[k][m] - th[m])
        c, s = ca.cos(th[m]), ca.sin(th[m])
        e_x = c * z_x + s * z_y
        e_y = -s * z_x + c * z_y
        running = q[0] * e_x**2 + q[1] * e_y**2 + q[2] * e_th**2
        if r[0] or r[1]:
            running = running + r[0] * plan[m - 1, 0] ** 2 + r[1] * plan[m - 1, 1] ** 2
        total = total + running
    cost = total * dt + 0.5 * (e_x**2 + e_y**2 + e_th**2)
    return cost, e_y


# ---------------------------------------------------------------------------------------------
# The joint (centralised) problem


@functools.lru_cache(maxsize=8)
def _joint_nlp(key: tuple):
    """The joint NLP of a structure key (see _joint_key); parameters p = [X0, REF, OFF]."""
    import casadi as ca

    (robots, steps, dt, neighbors, mu, q, r, terminal) = key
    u = ca.SX.sym("u", robots * steps * 2)
    x0 = ca.SX.sym("x0", robots * 3)
    ref = ca.SX.sym("ref", (steps + 1) * 3)
    off = ca.SX.sym("off", (steps + 1) * robots * 2)
    plans = [ca.reshape(u[j * steps * 2 : (j + 1) * steps * 2], 2, steps).T for j in range(robots)]
    rolls = [_rollout(ca, x0[3 * j : 3 * j + 3], plans[j], dt) for j in range(robots)]

    def offset(m, j, d):
        return off[(m * robots + j) * 2 + d]

    total = 0
    lateral = []
    for j in range(robots):
        nbrs = neighbors[j]
        gain = mu[j] + len(nbrs)
        dx, dy = [], []
        for m in range(steps + 1):
            sx = mu[j] * ref[3 * m]
            sy = mu[j] * ref[3 * m + 1]
            for i in nbrs:
                sx = sx + rolls[i][0][m] - offset(m, i, 0)
                sy = sy + rolls[i][1][m] - offset(m, i, 1)
            dx.append(sx / gain + offset(m, j, 0))
            dy.append(sy / gain + offset(m, j, 1))
        x, y, th = rolls[j]
        ref_th = [ref[3 * m + 2] for m in range(steps + 1)]
        cost, e_y = _robot_cost(
            ca,
            x,
            y,
            th,
            plans[j],
            dx,
            dy,
            [rolls[i][2] for i in nbrs],
            [1.0] * len(nbrs),
            ref_th,
            mu[j],
            q,
            r,
            dt,
        )
        total = total + cost
        lateral.append(e_y)
    nlp = {"x": u, "p": ca.vertcat(x0, ref, off), "f": total}
    if terminal:
        nlp["g"] = ca.vertcat(*lateral)
    solver = ca.nlpsol("central", "ipopt", nlp, _ipopt_options())
    objective = ca.Function("objective", [u, nlp["p"]], [total])
    return solver, objective


def _joint_key(scenario: Scenario, terminal: bool) -> tuple:
    return (
        scenario.robot_count,
        scenario.mpc.horizon_steps,
        float(scenario.run.dt_s),
        tuple(tuple(int(i) for i in n) for n in scenario.neighbors),
        tuple(float(m) for m in scenario.mu),
        tuple(float(v) for v in scenario.mpc.q),
        tuple(float(v) for v in scenario.mpc.r),
        bool(terminal),
    )


def opening_plans(problem: StepProblem, previous_plans: np.ndarray) -> np.ndarray:
    """The warm start: previous plans shifted by one; at step 0 (all zeros) v_max/2, omega 0."""
    if not np.any(previous_plans):
        start = np.zeros_like(previous_plans)
        start[..., 0] = problem.v_max_mps / 2
        return start
    return shifted_plan(previous_plans)


def _stats_iterations(solver) -> int:
    try:
        return int(solver.stats()["iter_count"])
    except (KeyError, RuntimeError):
        return -1


class _WarmStarted(OneShotSearch):
    """The references open from the shifted previous plans, or at step 0 from v_max / 2."""

    def opening_plans(self, previous_plans: np.ndarray) -> np.ndarray:
        return opening_plans(self.problem, previous_plans)


class CentralSearch(_WarmStarted):
    """The joint NMPC as a StepSolver: every robot of the scenario in one batch (in-process
    only); `repaired` reports IPOPT's success, `generations` its iterations."""

    terminal = True

    def __init__(self, scenario, problem, previous_plans, rngs, exchange, timing=None) -> None:
        if len(problem.robots) != scenario.robot_count:
            raise ValueError("the centralised reference needs every robot in one batch")
        super().__init__(scenario, problem, previous_plans, exchange, timing)

    def run(self, stop_early: StopEarly | None = None) -> None:
        if self.solved:
            return
        scenario, problem = self.scenario, self.problem
        robots, steps = scenario.robot_count, problem.horizon_steps
        solver, _ = _joint_nlp(_joint_key(scenario, self.terminal))
        lower, upper = problem.bounds
        lbx, ubx = np.tile(lower, robots * steps), np.tile(upper, robots * steps)
        kwargs = {
            "x0": np.clip(self.opening, lower, upper).reshape(-1),
            "p": _joint_params(problem),
        }
        kwargs.update(lbx=lbx, ubx=ubx)
        if self.terminal:
            kwargs.update(lbg=0.0, ubg=0.0)
        sol = solver(**kwargs)
        self.plans = np.clip(np.asarray(sol["x"]).reshape(-1), lbx, ubx).reshape(robots, steps, 2)
        self.iterations[:] = _stats_iterations(solver)
        self.converged[:] = bool(solver.stats().get("success", False))
        self.nbr_plans = self.exchange(1, self.plans)
        self.solved = True


class CentralFreeSearch(CentralSearch):
    """The joint NMPC without the terminal constraint."""

    terminal = False


def _joint_params(problem: StepProblem) -> np.ndarray:
    """[X0 (M*3), REF ((N+1)*3), OFF ((N+1)*M*2)] of a batch problem of all robots."""
    return np.concatenate(
        [
            problem.state.reshape(-1),
            problem.reference[0].reshape(-1),
            np.moveaxis(problem.own_offset, 0, 1).reshape(-1),
        ]
    )


def joint_objective(scenario: Scenario, problem: StepProblem, plans: np.ndarray) -> float:
    """sum_j J_j of plans (M, N, 2) as the CasADi model computes it (for tests)."""
    _, objective = _joint_nlp(_joint_key(scenario, False))
    return float(objective(plans.reshape(-1), _joint_params(problem)))


# ---------------------------------------------------------------------------------------------
# One robot's problem (6): the exact best response


@functools.lru_cache(maxsize=16)
def _robot_nlp(key: tuple):
    """Robot problem: p = [state (3), desired ((N+1)*2), nbr_theta (K*(N+1)), nbr_w (K),
    ref_theta (N+1), mu]."""
    import casadi as ca

    steps, width, dt, q, r, terminal = key
    u = ca.SX.sym("u", steps * 2)
    state = ca.SX.sym("s", 3)
    desired = ca.SX.sym("d", (steps + 1) * 2)
    nbr_th = ca.SX.sym("nt", width * (steps + 1))
    nbr_w = ca.SX.sym("nw", width)
    ref_th = ca.SX.sym("rt", steps + 1)
    mu = ca.SX.sym("mu")
    plan = ca.reshape(u, 2, steps).T
    x, y, th = _rollout(ca, state, plan, dt)
    cost, e_y = _robot_cost(
        ca,
        x,
        y,
        th,
        plan,
        [desired[2 * m] for m in range(steps + 1)],
        [desired[2 * m + 1] for m in range(steps + 1)],
        [[nbr_th[k * (steps + 1) + m] for m in range(steps + 1)] for k in range(width)],
        [nbr_w[k] for k in range(width)],
        [ref_th[m] for m in range(steps + 1)],
        mu,
        q,
        r,
        dt,
    )
    p = ca.vertcat(state, desired, nbr_th, nbr_w, ref_th, mu)
    nlp = {"x": u, "p": p, "f": cost}
    if terminal:
        nlp["g"] = e_y
    solver = ca.nlpsol("robot", "ipopt", nlp, _ipopt_options())
    functions = ca.Function("robot_cost", [u, p], [cost, e_y, ca.gradient(cost, u)])
    return solver, functions


def _robot_key(problem: StepProblem, terminal: bool) -> tuple:
    return (
        problem.horizon_steps,
        problem.nbr_weight.shape[1],
        float(problem.dt_s),
        tuple(float(v) for v in problem.q),
        tuple(float(v) for v in problem.r),
        bool(terminal),
    )


def _robot_params(problem: StepProblem, nbh: Neighbourhood, b: int) -> np.ndarray:
    return np.concatenate(
        [
            problem.state[b],
            nbh.desired[b].reshape(-1),
            nbh.nbr_theta[b].reshape(-1),
            problem.nbr_weight[b],
            problem.reference[b, :, 2],
            [problem.mu[b]],
        ]
    )


def best_response(
    problem: StepProblem,
    nbh: Neighbourhood,
    b: int,
    warm_plans: list[np.ndarray],
    *,
    terminal: bool = True,
) -> tuple[np.ndarray, int, bool]:
    """Robot b's exact solution of (6) against the neighbourhood nbh: (plan (N, 2), iterations,
    converged). Started from each of warm_plans; the feasible one of lowest cost is kept."""
    solver, _ = _robot_nlp(_robot_key(problem, terminal))
    steps = problem.horizon_steps
    lower, upper = problem.bounds
    lbx, ubx = np.tile(lower, steps), np.tile(upper, steps)
    params = _robot_params(problem, nbh, b)
    best, best_cost, iters, converged = None, np.inf, 0, False
    for warm in warm_plans:
        kwargs = {"x0": np.clip(warm, lower, upper).reshape(-1), "p": params}
        kwargs.update(lbx=lbx, ubx=ubx)
        if terminal:
            kwargs.update(lbg=0.0, ubg=0.0)
        sol = solver(**kwargs)
        stats = solver.stats()
        iters += int(stats.get("iter_count", 0))
        x = np.clip(np.asarray(sol["x"]).reshape(-1), lbx, ubx)
        feasible = (not terminal) or abs(float(sol["g"][0])) <= FEASIBLE_TOL
        cost = float(sol["f"])
        if best is None or (feasible and cost < best_cost):
            best, best_cost = x.reshape(steps, 2), (cost if feasible else np.inf)
            converged = bool(stats.get("success", False)) and feasible
    return best, iters, converged


def robot_cost_function(problem: StepProblem, nbh: Neighbourhood, b: int):
    """(plan (N, 2)) -> (J_j, e_jy(t_k + T), dJ/du (N, 2)) from the CasADi model (for tests)."""
    _, functions = _robot_nlp(_robot_key(problem, False))
    params = _robot_params(problem, nbh, b)

    def evaluate(plan: np.ndarray):
        cost, e_y, grad = functions(np.asarray(plan, dtype=float).reshape(-1), params)
        return float(cost), float(e_y), np.asarray(grad).reshape(-1, 2)

    return evaluate


class ExactSearch(_WarmStarted):
    """The exact distributed reference as a StepSolver: each robot of the batch solves (6)
    exactly (IPOPT, e_jy(t_k + T) = 0) against its neighbours' plans, in `exchanges` Jacobi
    rounds (round l against the plans of round l - 1; round 0 the shifted previous plans). In
    one process or over Zenoh alike: the rounds go through the exchange."""

    exchanges = 2

    def __init__(self, scenario, problem, previous_plans, rngs, exchange, timing=None) -> None:
        super().__init__(scenario, problem, previous_plans, exchange, timing)

    def run(self, stop_early: StopEarly | None = None) -> None:
        if self.solved:
            return
        for round_ in range(1, self.exchanges + 1):
            nbh = neighbourhood(self.problem, self.nbr_plans)
            new = np.empty_like(self.plans)
            for b in range(len(self.plans)):
                new[b], its, self.converged[b] = best_response(
                    self.problem, nbh, b, [self.plans[b]]
                )
                self.iterations[b] += its
            self.plans = new
            self.nbr_plans = self.exchange(round_, self.plans)
        self.solved = True


class ExactOneSearch(ExactSearch):
    """The same with one exchange per step (the case that cycles)."""

    exchanges = 1


def nash_gap(
    problem: StepProblem,
    plans: np.ndarray,
    nbr_plans: np.ndarray,
    *,
    terminal: bool = True,
    extra_starts: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Each robot's Nash gap at a step: J_j(its plan) - J_j(its exact best response), both
    against its neighbours' final plans nbr_plans (B, K, N, 2), both by plan_costs.

    plans: (B, N, 2). The best response is solved from the plan itself (and from extra_starts
    (B, N, 2) if given). terminal: the best response keeps e_jy(t_k + T) = 0 (problem (6)).
    Returns cost, best_cost, gap (B,), best_plans (B, N, 2).
    """
    nbh = neighbourhood(problem, nbr_plans)
    cost = plan_costs(problem, nbh, plans[:, None])[:, 0]
    best = np.empty_like(plans)
    for b in range(len(plans)):
        starts = [plans[b]] + ([extra_starts[b]] if extra_starts is not None else [])
        best[b], _, _ = best_response(problem, nbh, b, starts, terminal=terminal)
    best_cost = plan_costs(problem, nbh, best[:, None])[:, 0]
    return {"cost": cost, "best_cost": best_cost, "gap": cost - best_cost, "best_plans": best}
