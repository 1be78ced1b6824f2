"""The SQP baseline of Section IV-B: each robot solves problem (6) once per step with SLSQP."""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import functools
import warnings
from collections.abc import Callable, Iterator

import numpy as np
from numba import njit
from scipy.optimize import minimize

from agents.mpc.kernels import rollout_plan, wrap_scalar
from agents.mpc.problem import Neighbourhood, StepProblem, neighbourhood
from agents.mpc.solver import Exchange, OneShotSearch, StepTiming, StopEarly
from world.model.scenario import Scenario

# A step's time is bounded by the iteration count (docs/decisions.md, "The SQP baseline").
MAX_ITERATIONS = 100
# SLSQP's ftol is absolute and J_j is ~1e-4 near the formation: scaled, it stops at the optimum
# sooner; scaled further, the equality constraint slips.
COST_SCALE = 1e3
FTOL = 1e-9  # on COST_SCALE * J_j
# |e_jy(t_k + T)| below this (metres, times the gain N_j + mu_j) counts as meeting the constraint.
FEASIBLE_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class RobotSolve:
    """One robot's SLSQP answer: plan (N, 2) inside the box, iterations, residual, history."""

    plan: np.ndarray
    iterations: int
    residual: float
    cost_history: np.ndarray


class SqpSearch(OneShotSearch):
    """The SQP baseline as a StepSolver: every robot of the batch solves problem (6) with SLSQP
    against its neighbours' opening plans (their shifted previous plans, exchange 0), warm-started
    from its own; the solutions are exchanged (exchange 1) and, with mpc.sqp_exchanges > 1,
    solved again against each other's (Jacobi rounds), then judged against the last. It runs
    to convergence in one `run` (stop_early is not asked; there is nothing to resume).

    Batch-agnostic: B = M in one process, B = 1 in an agent. generations reports SLSQP
    iterations; repaired, whether |e_jy(t_k + T)| <= FEASIBLE_TOL against the neighbour plans
    the robot solved with; cost_history: (B, L) the cost after each iteration, NaN-padded to
    L = ccpso.generations.
    """

    def __init__(
        self,
        scenario: Scenario,
        problem: StepProblem,
        previous_plans: np.ndarray,
        rngs: list[np.random.Generator],
        exchange: Exchange,
        timing: StepTiming | None = None,
        *,
        max_iterations: int = MAX_ITERATIONS,
    ) -> None:
        self.max_iterations = max_iterations
        super().__init__(scenario, problem, previous_plans, exchange, timing)

    def run(self, stop_early: StopEarly | None = None) -> None:
        if self.solved:
            return
        width = self.history.shape[1]
        filled = np.zeros(len(self.opening), dtype=np.int64)
        with one_blas_thread():
            # mpc.sqp_exchanges Jacobi rounds: each robot re-solves from its own last answer
            # against the neighbours' answers of the round before.
            for round_ in range(1, self.scenario.mpc.sqp_exchanges + 1):
                nbh = neighbourhood(self.problem, self.nbr_plans)
                start = self.opening if round_ == 1 else self.plans.copy()
                for b in range(len(self.opening)):
                    solved = solve_robot(
                        robot_problem(self.problem, b),
                        robot_neighbourhood(nbh, b),
                        start[b],
                        self.max_iterations,
                    )
                    self.plans[b] = solved.plan
                    self.iterations[b] += solved.iterations
                    self.converged[b] = solved.residual <= FEASIBLE_TOL
                    count = min(width - filled[b], len(solved.cost_history))
                    self.history[b, filled[b] : filled[b] + count] = solved.cost_history[:count]
                    filled[b] += count
                self.nbr_plans = self.exchange(round_, self.plans)
        self.solved = True


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run SLSQP's LAPACK calls on one OpenBLAS thread, then restore the thread count.

    Its matrices are 20 x 20: a BLAS thread pool only spins and competes for the cores. No-op
    where no OpenBLAS is found in the process (another BLAS, or not Linux).
    """
    controls = _openblas_thread_controls()
    before = [get() for get, _ in controls]
    for _, set_threads in controls:
        set_threads(1)
    try:
        yield
    finally:
        for (_, set_threads), count in zip(controls, before, strict=True):
            set_threads(count)


# SciPy's and NumPy's wheels bundle OpenBLAS with prefixed symbols; a system one has plain names.
_OPENBLAS_THREAD_SYMBOLS = (
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("openblas_get_num_threads", "openblas_set_num_threads"),
)


@functools.cache
def _openblas_thread_controls() -> tuple[tuple[Callable[[], int], Callable[[int], None]], ...]:
    """(get, set) thread-count functions of each OpenBLAS loaded in this process."""
    try:
        with open("/proc/self/maps") as maps:
            paths = sorted(
                {
                    parts[5]
                    for parts in (line.split() for line in maps)
                    if len(parts) >= 6 and "openblas" in parts[5].rsplit("/", 1)[-1]
                }
            )
    except OSError:
        return ()
    controls = []
    for path in paths:
        try:
            library = ctypes.CDLL(path)
        except OSError:
            continue
        for get_name, set_name in _OPENBLAS_THREAD_SYMBOLS:
            get = getattr(library, get_name, None)
            set_threads = getattr(library, set_name, None)
            if get is not None and set_threads is not None:
                controls.append((get, set_threads))
                break
    return tuple(controls)


def robot_problem(problem: StepProblem, b: int) -> StepProblem:
    """Row b of a batch problem as a batch of one (every array keeps its leading axis)."""
    rows = slice(b, b + 1)
    arrays = {
        f.name: getattr(problem, f.name)[rows]
        for f in dataclasses.fields(problem)
        if f.name not in ("robots", "q", "r", "dt_s", "v_max_mps", "omega_max_radps")
    }
    return dataclasses.replace(problem, robots=(problem.robots[b],), **arrays)


def robot_neighbourhood(nbh: Neighbourhood, b: int) -> Neighbourhood:
    rows = slice(b, b + 1)
    return Neighbourhood(
        desired=nbh.desired[rows], nbr_theta=nbh.nbr_theta[rows], gain=nbh.gain[rows]
    )


def solve_robot(
    problem: StepProblem, nbh: Neighbourhood, warm_plan: np.ndarray, max_iterations: int
) -> RobotSolve:
    """min J_j(u) s.t. 0 <= v <= V_max, |omega| <= Omega_max, e_jy(t_k + T) = 0; B = 1.

    warm_plan: (N, 2) the start point (clipped into the box). The returned plan is SLSQP's last
    iterate clipped into the box (SLSQP may step outside its bounds by round-off).
    """
    steps = warm_plan.shape[0]
    lower, upper = (np.tile(bound, steps) for bound in problem.bounds)
    oracle = _Oracle(problem, nbh)
    x0 = np.clip(warm_plan.reshape(-1), lower, upper)
    history: list[float] = []

    def record(xk: np.ndarray) -> None:
        history.append(oracle(xk)[0])

    with warnings.catch_warnings():
        # Bounds may be touched by round-off; the result is clipped below.
        warnings.simplefilter("ignore", RuntimeWarning)
        solution = minimize(
            lambda x: COST_SCALE * oracle(x)[0],
            x0,
            jac=lambda x: COST_SCALE * oracle(x)[1],
            method="SLSQP",
            bounds=list(zip(lower, upper, strict=True)),
            constraints=[
                {"type": "eq", "fun": lambda x: oracle(x)[2], "jac": lambda x: oracle(x)[3]}
            ],
            callback=record,
            options={"maxiter": max_iterations, "ftol": FTOL},
        )
    x = solution.x if np.all(np.isfinite(solution.x)) else x0
    x = np.clip(x, lower, upper)
    residual = abs(float(oracle(x)[2][0]))
    return RobotSolve(
        plan=x.reshape(steps, 2),
        iterations=int(solution.nit),
        residual=residual,
        cost_history=np.asarray(history),
    )


class _Oracle:
    """Cost J_j, its gradient, e_jy(t_k + T) and its gradient at a flat plan x (2N,).

    All four come from one compiled pass (cost_and_gradients), which the tests hold to
    agents.problem's plan_costs and terminal_lateral_error (values) and to central differences
    of them (gradients). The last point asked for is cached: SLSQP asks for f, grad f, c and
    grad c at the same x.
    """

    def __init__(self, problem: StepProblem, nbh: Neighbourhood) -> None:
        self.args = robot_arrays(problem, nbh)
        self.key: bytes | None = None
        self.value: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None

    def __call__(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        key = x.tobytes()
        if key != self.key or self.value is None:
            plan = np.array(x, dtype=float).reshape(-1, 2)
            cost_grad = np.empty_like(plan)
            lateral_grad = np.empty_like(plan)
            cost, lateral = cost_and_gradients(plan, *self.args, cost_grad, lateral_grad)
            self.value = (
                cost,
                cost_grad.reshape(-1),
                np.array([lateral]),
                lateral_grad.reshape(1, -1),
            )
            self.key = key
        return self.value


def robot_arrays(problem: StepProblem, nbh: Neighbourhood) -> tuple:
    """The arguments of cost_and_gradients after the plan, for a batch-of-one problem."""
    return (
        np.ascontiguousarray(problem.state[0]),
        np.ascontiguousarray(nbh.desired[0]),
        np.ascontiguousarray(nbh.nbr_theta[0]),
        np.ascontiguousarray(problem.nbr_weight[0]),
        np.ascontiguousarray(problem.reference[0, :, 2]),
        float(problem.mu[0]),
        float(nbh.gain[0]),
        np.asarray(problem.q, dtype=float),
        np.asarray(problem.r, dtype=float),
        float(problem.dt_s),
    )


@njit(cache=True)
def cost_and_gradients(
    plan, state, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt, cost_grad, lat_grad
):
    """J_j (5) and e_jy(t_k + T) of one plan (N, 2), with their gradients by the adjoint.

    state (3,); desired (N + 1, 2) X_jd; nbr_theta (K, N + 1); nbr_weight (K,); ref_theta
    (N + 1,); mu, gain = N_j + mu_j scalars; q (3,), r (2,). Writes dJ/du and de_jy/du into
    cost_grad and lat_grad (N, 2); returns (J, e_jy). The value is the arithmetic of
    agents.kernels.cost_batch; the angle wrap is differentiated as the identity (a.e.).
    """
    steps = plan.shape[0]
    trace = np.empty((5, steps + 1))
    rollout_plan(state, plan, dt, trace)
    x, y, theta, cos_theta, sin_theta = trace[0], trace[1], trace[2], trace[3], trace[4]
    # Partials of J in x_m, y_m, theta_m (m = 1..N), chained through the rollout afterwards.
    g_x = np.zeros(steps + 1)
    g_y = np.zeros(steps + 1)
    g_theta = np.zeros(steps + 1)
    total = 0.0
    e_x = e_y = e_theta = 0.0
    for m in range(1, steps + 1):
        z_x = gain * (desired[m, 0] - x[m])
        z_y = gain * (desired[m, 1] - y[m])
        e_theta = mu * wrap_scalar(ref_theta[m] - theta[m])
        turn_gain = mu  # d e_theta / d theta_m = -(mu + sum of weights)
        for k in range(nbr_theta.shape[0]):
            e_theta = e_theta + nbr_weight[k] * wrap_scalar(nbr_theta[k, m] - theta[m])
            turn_gain += nbr_weight[k]
        c = cos_theta[m]
        s = sin_theta[m]
        e_x = c * z_x + s * z_y
        e_y = -s * z_x + c * z_y
        running = q[0] * (e_x * e_x) + q[1] * (e_y * e_y) + q[2] * (e_theta * e_theta)
        v = plan[m - 1, 0]
        w = plan[m - 1, 1]
        running = running + r[0] * (v * v) + r[1] * (w * w)
        total += running
        a_x = 2.0 * q[0] * dt * e_x
        a_y = 2.0 * q[1] * dt * e_y
        a_theta = 2.0 * q[2] * dt * e_theta
        if m == steps:
            a_x += e_x
            a_y += e_y
            a_theta += e_theta
        g_x[m] = -gain * (a_x * c - a_y * s)
        g_y[m] = -gain * (a_x * s + a_y * c)
        g_theta[m] = a_x * e_y - a_y * e_x - turn_gain * a_theta
    cost = total * dt + 0.5 * (e_x * e_x + e_y * e_y + e_theta * e_theta)
    _adjoint(plan, cos_theta, sin_theta, g_x, g_y, g_theta, dt, cost_grad)
    for m in range(steps):
        cost_grad[m, 0] += 2.0 * r[0] * plan[m, 0] * dt
        cost_grad[m, 1] += 2.0 * r[1] * plan[m, 1] * dt
    # e_jy(t_k + T) = -sin(theta_N) z_x + cos(theta_N) z_y at m = N: the same chain, one term.
    g_x[:] = 0.0
    g_y[:] = 0.0
    g_theta[:] = 0.0
    g_x[steps] = gain * sin_theta[steps]
    g_y[steps] = -gain * cos_theta[steps]
    g_theta[steps] = -e_x
    _adjoint(plan, cos_theta, sin_theta, g_x, g_y, g_theta, dt, lat_grad)
    return cost, e_y


@njit(cache=True)
def _adjoint(plan, cos_theta, sin_theta, g_x, g_y, g_theta, dt, grad):
    """Chain partials in x_m, y_m, theta_m (m = 1..N, each (N + 1,)) into grad (N, 2) in u.

    x_m = x_0 + sum_{n<m} v_n dt cos theta_n (y likewise), theta_m = theta_0 + sum_{n<m} w_n dt.
    """
    steps = plan.shape[0]
    later_x = 0.0  # sum_{m > n} g_x[m]
    later_y = 0.0
    later_theta = 0.0  # sum_{m > n} of the total derivative in theta_m
    for n in range(steps - 1, -1, -1):
        # theta_{n+1} acts directly and through x_m, y_m for m > n + 1 (via v_{n+1}).
        through = 0.0
        if n + 1 < steps:
            through = (
                plan[n + 1, 0] * dt * (-sin_theta[n + 1] * later_x + cos_theta[n + 1] * later_y)
            )
        later_theta += g_theta[n + 1] + through
        later_x += g_x[n + 1]
        later_y += g_y[n + 1]
        grad[n, 0] = dt * (cos_theta[n] * later_x + sin_theta[n] * later_y)
        grad[n, 1] = dt * later_theta
