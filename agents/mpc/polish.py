"""Local polish of a CCPSO global best: a compiled Gauss-Newton SQP on the robot's own problem (6).

J_j (5) is a sum of squares, so its Gauss-Newton model is exact to first order and cheap: the
residuals rho (weighted e_x, e_y, e_theta at m = 1..N, and the R terms) and their Jacobian come
from one forward pass of sensitivities. Each iteration solves the equality-constrained model
min |rho + A d|^2 s.t. e_jy(t_k + T) + c d = 0 over the inputs not held at a bound, then
backtracks on J + penalty * |e_jy| with the step projected into the box. The caller repairs
and re-costs the result, so the swarm's global best stays a repaired plan of its own problem.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from agents.mpc.kernels import (
    COS,
    SIN,
    THETA,
    X,
    Y,
    _cost,
    _roll_repaired,
    rollout_plan,
    wrap_scalar,
)

# A step whose largest input change is below this (rad/s or m/s) ends the polish.
STEP_TOL = 1e-10
BACKTRACKS = 10
# Levenberg damping relative to the model's diagonal: the omega directions are flat (cost
# Hessian condition ~1e5, docs/decisions.md), and the damping keeps their steps finite.
DAMPING = 1e-9


@njit(cache=True)
def residuals(plan, state, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt, out):
    """Residuals rho (R,) of plan (N, 2) with J_j = |rho|^2, their Jacobian, and e_jy(t_k + T).

    out: (res (R,), jac (R, 2N), lateral_row (2N,)) written in place, R = 5N (the R rows are
    zero when r = 0); columns are u flattened [v_0, omega_0, v_1, ...]. Returns (J, e_jy).
    The arithmetic of kernels._cost, differentiated with the angle wrap as the identity (a.e.).
    """
    steps = plan.shape[0]
    scratch = (np.empty((5, steps + 1)), np.empty((3, 2 * steps)))
    args = (state, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt)
    return _residuals(plan, args, out, scratch, True)


@njit(cache=True)
def _residuals(plan, args, out, scratch, jacobian):
    """residuals with args (state, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r,
    dt) and scratch (trace (5, N + 1), sensitivities (3, 2N)); without `jacobian` only res
    and the returned (J, e_jy) are written, with the same arithmetic (the same bits)."""
    state, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt = args
    res, jac, lateral_row = out
    trace, sensitivity = scratch
    steps = plan.shape[0]
    rollout_plan(state, plan, dt, trace)
    # d x_m / du, d y_m / du, d theta_m / du (rows 0, 1, 2), advanced from m - 1 to m
    if jacobian:
        sensitivity[:] = 0.0
        jac[:] = 0.0
    total = 0.0
    lateral = 0.0
    for m in range(1, steps + 1):
        if jacobian:
            v = plan[m - 1, 0]
            c_prev, s_prev = trace[COS, m - 1], trace[SIN, m - 1]
            for col in range(2 * (m - 1)):  # the inputs before m - 1 (the rest are still zero)
                sensitivity[0, col] -= v * dt * s_prev * sensitivity[2, col]
                sensitivity[1, col] += v * dt * c_prev * sensitivity[2, col]
            sensitivity[0, 2 * (m - 1)] += dt * c_prev
            sensitivity[1, 2 * (m - 1)] += dt * s_prev
            sensitivity[2, 2 * (m - 1) + 1] += dt
        theta = trace[THETA, m]
        z_x = gain * (desired[m, 0] - trace[X, m])
        z_y = gain * (desired[m, 1] - trace[Y, m])
        e_theta = mu * wrap_scalar(ref_theta[m] - theta)
        turn_gain = mu
        for k in range(nbr_theta.shape[0]):
            e_theta += nbr_weight[k] * wrap_scalar(nbr_theta[k, m] - theta)
            turn_gain += nbr_weight[k]
        c, s = trace[COS, m], trace[SIN, m]
        e_x = c * z_x + s * z_y
        e_y = -s * z_x + c * z_y
        terminal = 0.5 if m == steps else 0.0
        w_x = math.sqrt(q[0] * dt + terminal)
        w_y = math.sqrt(q[1] * dt + terminal)
        w_theta = math.sqrt(q[2] * dt + terminal)
        row = 3 * (m - 1)
        res[row] = w_x * e_x
        res[row + 1] = w_y * e_y
        res[row + 2] = w_theta * e_theta
        if jacobian:
            for col in range(2 * m):  # x_m, y_m, theta_m depend on the inputs before m only
                d_x, d_y, d_theta = sensitivity[0, col], sensitivity[1, col], sensitivity[2, col]
                de_x = gain * (-c * d_x - s * d_y) + e_y * d_theta
                de_y = gain * (s * d_x - c * d_y) - e_x * d_theta
                jac[row, col] = w_x * de_x
                jac[row + 1, col] = w_y * de_y
                jac[row + 2, col] = -w_theta * turn_gain * d_theta
                if m == steps:
                    lateral_row[col] = de_y
        if m == steps:
            lateral = e_y
    for n in range(steps):
        for i in range(2):
            weight = math.sqrt(r[i] * dt)
            row = 3 * steps + 2 * n + i
            res[row] = weight * plan[n, i]
            if jacobian:
                jac[row, 2 * n + i] = weight
    for row in range(res.shape[0]):
        total += res[row] * res[row]
    return total, lateral


@njit(cache=True)
def _normal_equations(jac, res, gram, grad):
    """gram = jac^T jac (upper triangle) and grad = jac^T res, from the rows' structure that
    residuals writes: the three rows of step m are zero past column 2m, each R row has one
    entry. A hand-written sum: BLAS's dispatch costs more than these 20 x 20 products."""
    cols = jac.shape[1]
    steps = cols // 2
    for i in range(cols):
        grad[i] = 0.0
        for j in range(i, cols):
            gram[i, j] = 0.0
    for m in range(1, steps + 1):
        for row in range(3 * (m - 1), 3 * m):
            for i in range(2 * m):
                a = jac[row, i]
                grad[i] += a * res[row]
                for j in range(i, 2 * m):
                    gram[i, j] += a * jac[row, j]
    for col in range(cols):
        row = 3 * steps + col
        grad[col] += jac[row, col] * res[row]
        gram[col, col] += jac[row, col] * jac[row, col]


@njit(cache=True, inline="always")
def _cholesky_solve(factor, b, n):
    """Solve L L^T x = b[:n] in place, L the lower triangle of factor[:n, :n]."""
    for i in range(n):
        total = b[i]
        for j in range(i):
            total -= factor[i, j] * b[j]
        b[i] = total / factor[i, i]
    for i in range(n - 1, -1, -1):
        total = b[i]
        for j in range(i + 1, n):
            total -= factor[j, i] * b[j]
        b[i] = total / factor[i, i]


@njit(cache=True)
def _model_step(gram, grad, lateral_row, lateral, held, free, work, solution):
    """The Gauss-Newton SQP step over the inputs not held; gram the upper triangle of
    jac^T jac. Writes free[:F] and solution[:F + 1] ([d, multiplier]); returns F.

    The KKT system [[G, a], [a^T, -1e-14]] [d, lambda] = [-g, -e_jy] (G damped, positive
    definite) by the Schur complement of G: a Cholesky factor and two solves, where an LU of
    the whole system costs twice as much. work: (2N + 1, 2N) scratch; its last row holds
    G^-1 a."""
    cols = gram.shape[0]
    count = 0
    for col in range(cols):
        if not held[col]:
            free[count] = col
            count += 1
    if count == 0:
        return 0
    scale = 0.0
    for i in range(count):
        scale = max(scale, gram[free[i], free[i]])
    # Cholesky of the damped G over the free inputs, into work's lower triangle
    for i in range(count):
        for j in range(i + 1):
            total = gram[free[j], free[i]]
            if i == j:
                total += DAMPING * max(gram[free[i], free[i]], scale * 1e-6)
            for k in range(j):
                total -= work[i, k] * work[j, k]
            if i == j:
                work[i, i] = math.sqrt(total)
            else:
                work[i, j] = total / work[j, j]
    constraint = work[cols]
    for i in range(count):
        solution[i] = grad[free[i]]
        constraint[i] = lateral_row[free[i]]
    _cholesky_solve(work, solution, count)  # G^-1 g
    _cholesky_solve(work, constraint, count)  # G^-1 a
    along_g = 0.0
    along_a = 0.0
    for i in range(count):
        along_g += lateral_row[free[i]] * solution[i]
        along_a += lateral_row[free[i]] * constraint[i]
    # a singular constraint row (e_jy flat in the free inputs) stays finite by the -1e-14
    multiplier = (lateral - along_g) / (along_a + 1e-14)
    for i in range(count):
        solution[i] = -solution[i] - multiplier * constraint[i]
    solution[count] = multiplier
    return count


@njit(cache=True)
def polish_plan(
    plan, state, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt, lower, upper, its
):
    """At most `its` Gauss-Newton SQP iterations on plan (N, 2) in place; returns iterations.

    desired (N + 1, 2), nbr_theta (K, N + 1), nbr_weight (K,), ref_theta (N + 1,); lower and
    upper (2,) the box of [v, omega]. The plan stays inside the box.
    """
    steps = plan.shape[0]
    cols = 2 * steps
    rows = 5 * steps
    res = np.empty(rows)
    jac = np.empty((rows, cols))
    lateral_row = np.empty(cols)
    out = (res, jac, lateral_row)
    scratch = (np.empty((5, steps + 1)), np.empty((3, cols)))
    args = (state, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt)
    cost, lateral = _residuals(plan, args, out, scratch, True)
    penalty = 1.0
    multiplier = 0.0
    trial = np.empty_like(plan)
    flat = plan.reshape(cols)
    gram = np.empty((cols, cols))
    grad = np.empty(cols)  # half the gradient of J
    held = np.empty(cols, dtype=np.bool_)
    free = np.empty(cols, dtype=np.intp)
    work = np.empty((cols + 1, cols))
    solution = np.empty(cols + 1)
    done = 0
    for _ in range(its):
        done += 1
        _normal_equations(jac, res, gram, grad)
        # Inputs at a bound that the Lagrangian pushes outwards stay there this iteration; so
        # does a free input at a bound that the step would push out (then the model is solved
        # again without it).
        for col in range(cols):
            push = grad[col] + multiplier * lateral_row[col]
            lo, hi = lower[col % 2], upper[col % 2]
            held[col] = (flat[col] <= lo and push > 0.0) or (flat[col] >= hi and push < 0.0)
        for _ in range(cols):
            count = _model_step(gram, grad, lateral_row, lateral, held, free, work, solution)
            blocked = False
            for i in range(count):
                col, d = free[i], solution[i]
                if (d > 0.0 and flat[col] >= upper[col % 2]) or (
                    d < 0.0 and flat[col] <= lower[col % 2]
                ):
                    held[col] = True
                    blocked = True
            if not blocked or count == 0:
                break
        if count == 0:
            break
        multiplier = solution[count]
        # the multiplier of J is twice that of the half-gradient model; an exact penalty exceeds it
        penalty = max(penalty, 4.0 * abs(multiplier) + 1e-6)
        largest = 0.0
        # the largest step along the direction that stays in the box
        reach = 1.0
        for i in range(count):
            col, d = free[i], solution[i]
            largest = max(largest, abs(d))
            if d > 0.0:
                reach = min(reach, (upper[col % 2] - flat[col]) / d)
            elif d < 0.0:
                reach = min(reach, (lower[col % 2] - flat[col]) / d)
        if largest < STEP_TOL:
            break
        merit = cost + penalty * abs(lateral)
        accepted = False
        # First the step projected into the box, then (if that does not descend) the step
        # cut at the first bound it meets, which the model guarantees to descend.
        for projected in (True, False):
            alpha = 1.0 if projected else max(reach, 0.0)
            for _ in range(BACKTRACKS):
                trial_flat = trial.reshape(cols)
                trial_flat[:] = flat
                for i in range(count):
                    col = free[i]
                    value = flat[col] + alpha * solution[i]
                    trial_flat[col] = min(max(value, lower[col % 2]), upper[col % 2])
                # the merit only: the Jacobian is needed of the accepted trial alone
                trial_cost, trial_lateral = _residuals(trial, args, out, scratch, False)
                if trial_cost + penalty * abs(trial_lateral) < merit:
                    accepted = True
                    break
                alpha *= 0.5
            if accepted or reach >= 1.0:
                break
        if not accepted:
            break
        plan[:] = trial
        cost, lateral = _residuals(plan, args, out, scratch, True)
    return done


@njit(cache=True)
def polish_batch(problem, search, swarm, desired, nbr_theta, iterations):
    """Polish every robot's global best, repair and re-cost it; keep it where it is better.

    problem, search, swarm: the plain tuples of agents.mpc.kernels.generation_batch; desired
    (B, N + 1, 2) and nbr_theta (B, K, N + 1) the neighbourhood of the generation just run.
    Returns (B,) bool: where the polished plan replaced the global best.
    """
    states, _, nbr_weight, _, _, ref_theta, mu, gain, _, q, r, dt, omega_max = problem
    repair, at_target_m, lower, upper = search[0], search[1], search[4], search[5]
    global_best, global_rollout, global_cost, global_ok = swarm[7], swarm[8], swarm[9], swarm[10]
    batch, steps = global_best.shape[0], global_best.shape[1]
    kept = np.zeros(batch, dtype=np.bool_)
    terms = (desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt)
    fixed = (repair, at_target_m, dt, omega_max, math.cos(omega_max * dt), math.sin(omega_max * dt))
    candidate = np.empty((1, 1, steps, 2))
    traces = np.empty((1, 1, 5, steps + 1))
    for b in range(batch):
        plan = candidate[0, 0]
        plan[:] = global_best[b]
        polish_plan(
            plan,
            states[b],
            desired[b],
            nbr_theta[b],
            nbr_weight[b],
            ref_theta[b],
            mu[b],
            gain[b],
            q,
            r,
            dt,
            lower,
            upper,
            iterations,
        )
        x0, y0, theta0 = states[b, 0], states[b, 1], states[b, 2]
        target_x, target_y = desired[b, steps, 0], desired[b, steps, 1]
        good = _roll_repaired(
            x0,
            y0,
            theta0,
            math.cos(theta0),
            math.sin(theta0),
            candidate,
            0,
            0,
            target_x,
            target_y,
            fixed,
            traces,
        )
        cost = _cost(candidate, 0, 0, traces, b, terms)
        if cost < global_cost[b]:
            global_best[b] = plan
            global_rollout[b] = traces[0, 0]
            global_cost[b] = cost
            global_ok[b] = good
            kept[b] = True
    return kept
