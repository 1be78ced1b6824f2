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

from agents.mpc.kernels import _cost_one, _repair_one, _rollout_tail, rollout_plan, wrap_scalar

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
    The arithmetic of _cost_one, differentiated with the angle wrap as the identity (a.e.).
    """
    res, jac, lateral_row = out
    steps = plan.shape[0]
    cols = 2 * steps
    x = np.empty(steps + 1)
    y = np.empty(steps + 1)
    theta = np.empty(steps + 1)
    cos_theta = np.empty(steps + 1)
    sin_theta = np.empty(steps + 1)
    rollout_plan(state, plan, dt, x, y, theta, cos_theta, sin_theta)
    # d x_m / du, d y_m / du, d theta_m / du, advanced from m - 1 to m
    d_x = np.zeros(cols)
    d_y = np.zeros(cols)
    d_theta = np.zeros(cols)
    jac[:] = 0.0
    total = 0.0
    lateral = 0.0
    for m in range(1, steps + 1):
        v = plan[m - 1, 0]
        c_prev, s_prev = cos_theta[m - 1], sin_theta[m - 1]
        for col in range(cols):
            d_x[col] -= v * dt * s_prev * d_theta[col]
            d_y[col] += v * dt * c_prev * d_theta[col]
        d_x[2 * (m - 1)] += dt * c_prev
        d_y[2 * (m - 1)] += dt * s_prev
        d_theta[2 * (m - 1) + 1] += dt
        z_x = gain * (desired[m, 0] - x[m])
        z_y = gain * (desired[m, 1] - y[m])
        e_theta = mu * wrap_scalar(ref_theta[m] - theta[m])
        turn_gain = mu
        for k in range(nbr_theta.shape[0]):
            e_theta += nbr_weight[k] * wrap_scalar(nbr_theta[k, m] - theta[m])
            turn_gain += nbr_weight[k]
        c, s = cos_theta[m], sin_theta[m]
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
        for col in range(cols):
            de_x = gain * (-c * d_x[col] - s * d_y[col]) + e_y * d_theta[col]
            de_y = gain * (s * d_x[col] - c * d_y[col]) - e_x * d_theta[col]
            jac[row, col] = w_x * de_x
            jac[row + 1, col] = w_y * de_y
            jac[row + 2, col] = -w_theta * turn_gain * d_theta[col]
            if m == steps:
                lateral_row[col] = de_y
        if m == steps:
            lateral = e_y
    for n in range(steps):
        for i in range(2):
            weight = math.sqrt(r[i] * dt)
            row = 3 * steps + 2 * n + i
            res[row] = weight * plan[n, i]
            jac[row, 2 * n + i] = weight
    for row in range(res.shape[0]):
        total += res[row] * res[row]
    return total, lateral


@njit(cache=True)
def _model_step(jac, grad, lateral_row, lateral, held):
    """The Gauss-Newton SQP step over the inputs not held: (free (F,), [d (F,), multiplier])."""
    cols = jac.shape[1]
    count = 0
    free = np.empty(cols, dtype=np.intp)
    for col in range(cols):
        if not held[col]:
            free[count] = col
            count += 1
    free = free[:count]
    sub = np.ascontiguousarray(jac[:, free])
    gauss = sub.T @ sub
    kkt = np.zeros((count + 1, count + 1))
    rhs = np.empty(count + 1)
    scale = 0.0
    for i in range(count):
        scale = max(scale, gauss[i, i])
    for i in range(count):
        for j in range(count):
            kkt[i, j] = gauss[i, j]
        kkt[i, i] += DAMPING * max(gauss[i, i], scale * 1e-6)
        kkt[i, count] = lateral_row[free[i]]
        kkt[count, i] = lateral_row[free[i]]
        rhs[i] = -grad[free[i]]
    kkt[count, count] = -1e-14  # a singular constraint row (e_jy flat in the free inputs)
    rhs[count] = -lateral
    return free, np.linalg.solve(kkt, rhs)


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
    args = (state, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt)
    cost, lateral = residuals(plan, *args, out)
    penalty = 1.0
    multiplier = 0.0
    trial = np.empty_like(plan)
    flat = plan.reshape(cols)
    done = 0
    for _ in range(its):
        done += 1
        grad = jac.T @ res  # half the gradient of J
        # Inputs at a bound that the Lagrangian pushes outwards stay there this iteration; so
        # does a free input at a bound that the step would push out (then the model is solved
        # again without it).
        held = np.zeros(cols, dtype=np.bool_)
        for col in range(cols):
            push = grad[col] + multiplier * lateral_row[col]
            lo, hi = lower[col % 2], upper[col % 2]
            held[col] = (flat[col] <= lo and push > 0.0) or (flat[col] >= hi and push < 0.0)
        for _ in range(cols):
            free, solution = _model_step(jac, grad, lateral_row, lateral, held)
            count = free.shape[0]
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
                trial_cost, trial_lateral = residuals(trial, *args, out)
                if trial_cost + penalty * abs(trial_lateral) < merit:
                    accepted = True
                    break
                alpha *= 0.5
            if accepted or reach >= 1.0:
                break
        if not accepted:
            residuals(plan, *args, out)  # the Jacobian of the kept plan
            break
        plan[:] = trial
        cost, lateral = trial_cost, trial_lateral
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
    work = np.empty((5, steps + 1))
    for b in range(batch):
        plan = global_best[b].copy()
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
        x, y, theta, cos_theta, sin_theta = work[0], work[1], work[2], work[3], work[4]
        rollout_plan(states[b], plan, dt, x, y, theta, cos_theta, sin_theta)
        good = False
        if repair:
            good, touched = _repair_one(
                plan, desired[b, steps], dt, omega_max, at_target_m, x, y, cos_theta, sin_theta
            )
            if touched > 0:
                _rollout_tail(plan, dt, x, y, theta, cos_theta, sin_theta, steps - touched)
        cost = _cost_one(plan, x, y, theta, cos_theta, sin_theta, b, *terms)
        if cost < global_cost[b]:
            global_best[b] = plan
            global_rollout[b] = work
            global_cost[b] = cost
            global_ok[b] = good
            kept[b] = True
    return kept
