"""Compiled hot path of CCPSO: repair and cost of every particle, one plan at a time.

The same math as `agents.mpc.repair.repair_plans_numpy` and `agents.mpc.problem.plan_costs_numpy`
(the vectorised numpy reference the tests hold these kernels to), written as scalar loops that numba
compiles: a generation of 50 particles costs tens of microseconds here instead of milliseconds,
which is what makes 5 Hz with 100 generations possible for many robots on two cores.
Each plan's numbers come from the same scalar instructions whatever the batch, so one robot
gives the same bits in the in-process batch and in its own agent process.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI


@intrinsic
def _ceil(typingctx, value):
    """ceil of a float64 as a float64: LLVM's ceil, one rounding instruction, where math.ceil
    returns an int and so goes through an integer register and back (docs/decisions.md)."""
    sig = types.float64(types.float64)

    def codegen(context, builder, signature, args):
        return builder.call(builder.module.declare_intrinsic("llvm.ceil", [ir.DoubleType()]), args)

    return sig, codegen


@njit(cache=True, inline="always")
def wrap_scalar(angle: float) -> float:
    """Wrap to (-pi, pi] (a multiply, not a divide: this runs 30 times per plan)."""
    return angle - _TWO_PI * _ceil((angle - math.pi) * _INV_TWO_PI)


# Turns |omega dt| up to this (rad) rotate the heading's cos and sin by the turn's Taylor series
# (below an ulp there); larger ones take cos and sin of the heading itself.
TURN_SERIES_LIMIT = 0.5
# The series in z = turn^2, highest term first for Horner's rule: cos to z^8 (x^16), the
# coefficients (-1)^k / (2k)!; sin / turn - 1 to z^7 (x^15), (-1)^k / (2k + 1)! from k = 1.
_COS_SERIES = tuple((-1) ** k / math.factorial(2 * k) for k in range(8, -1, -1))
_SIN_SERIES = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(7, 0, -1))


@njit(cache=True, inline="always")
def _horner(z, coefficients):
    """The polynomial in z with these coefficients, highest first, by Horner's rule."""
    total = coefficients[0]
    for i in range(1, len(coefficients)):
        total = coefficients[i] + z * total
    return total


@njit(cache=True, inline="always")
def turned(theta_next, cos_theta, sin_theta, turn):
    """cos and sin of theta_next = theta + turn, given those of theta.

    A small turn rotates (cos, sin) by e^{i turn}, from the series of cos and sin to the
    x^16 and x^15 terms (the first left out is below 1e-19 for |turn| <= 0.5): a handful of
    multiply-adds that do not wait for each other, where libm's sincos costs several times
    more on the rollout's critical path. Deterministic either way."""
    if abs(turn) > TURN_SERIES_LIMIT:
        return math.cos(theta_next), math.sin(theta_next)
    z = turn * turn
    cos_turn = _horner(z, _COS_SERIES)
    sin_turn = turn + turn * z * _horner(z, _SIN_SERIES)
    return (
        cos_theta * cos_turn - sin_theta * sin_turn,
        sin_theta * cos_turn + cos_theta * sin_turn,
    )


# Rows of a rollout trace (5, N + 1): what a plan's Euler rollout leaves for the repair and the
# cost. The helpers below take whole arrays and the indices of the plan they work on, never a
# slice, and the per-plan ones are inlined: a slice's view and a call's arguments cost more than
# the maths (docs/decisions.md, "Kernels index, never slice, and inline the per-plan helpers").
X, Y, THETA, COS, SIN = 0, 1, 2, 3, 4


@njit(cache=True, inline="always")
def _roll(x0, y0, theta0, cos0, sin0, plans, b, p, dt, traces):
    """Euler rollout of plans[b, p] (N, 2) from (x0, y0, theta0) with cos0, sin0 of theta0
    into traces[b, p] (5, N + 1); plans (B, P, N, 2), traces (B, P, 5, N + 1)."""
    steps = plans.shape[2]
    x_m, y_m, theta_m, c, s = x0, y0, theta0, cos0, sin0
    traces[b, p, X, 0] = x_m
    traces[b, p, Y, 0] = y_m
    traces[b, p, THETA, 0] = theta_m
    traces[b, p, COS, 0] = c
    traces[b, p, SIN, 0] = s
    for m in range(steps):
        v = plans[b, p, m, 0]
        turn = plans[b, p, m, 1] * dt
        theta_m = theta_m + turn
        x_m = x_m + v * dt * c
        y_m = y_m + v * dt * s
        c, s = turned(theta_m, c, s, turn)
        traces[b, p, X, m + 1] = x_m
        traces[b, p, Y, m + 1] = y_m
        traces[b, p, THETA, m + 1] = theta_m
        traces[b, p, COS, m + 1] = c
        traces[b, p, SIN, m + 1] = s


@njit(cache=True, inline="always")
def _roll_tail(plans, b, p, dt, traces, first):
    """Redo traces[b, p] after plans[b, p, first, 1] changed: theta from first + 1 on, x, y
    from first + 2. The same operations as _roll, so the numbers of a rollout from scratch."""
    steps = plans.shape[2]
    for m in range(first, steps):
        turn = plans[b, p, m, 1] * dt
        theta_next = traces[b, p, THETA, m] + turn
        traces[b, p, THETA, m + 1] = theta_next
        c, s = turned(theta_next, traces[b, p, COS, m], traces[b, p, SIN, m], turn)
        traces[b, p, COS, m + 1] = c
        traces[b, p, SIN, m + 1] = s
        if m + 1 < steps:
            v_dt = plans[b, p, m + 1, 0] * dt
            traces[b, p, X, m + 2] = traces[b, p, X, m + 1] + v_dt * c
            traces[b, p, Y, m + 2] = traces[b, p, Y, m + 1] + v_dt * s


@njit(cache=True, inline="always")
def rollout_plan(state, plan, dt, trace):
    """Euler rollout of one plan (N, 2) from state (3,) into trace (5, N + 1): rows X, Y, THETA,
    COS, SIN (plan and trace C-contiguous)."""
    steps = plan.shape[0]
    _roll(
        state[0],
        state[1],
        state[2],
        math.cos(state[2]),
        math.sin(state[2]),
        plan.reshape((1, 1, steps, 2)),
        0,
        0,
        dt,
        trace.reshape((1, 1, 5, steps + 1)),
    )


@njit(cache=True, inline="always")
def _repair(plans, b, p, target_x, target_y, dt, omega_max, at_target_m, traces, cos_sat, sin_sat):
    """Repair plans[b, p] in place given its rollout traces[b, p]; cos_sat, sin_sat: of
    omega_max dt. Returns (ok, stages).

    See repair_plans_numpy for the geometry. Angles are handled as unit vectors: the turn to a
    root is one atan2 of (cross, dot) with the current heading, and the tail turns by products
    with cos/sin the rollout already has. Only omega_{N - stages} .. omega_{N-1} change.
    """
    steps = plans.shape[2]
    end_x = traces[b, p, X, steps]
    end_y = traces[b, p, Y, steps]
    if math.hypot(target_x - end_x, target_y - end_y) <= at_target_m:
        return True, 0
    cos_tail = 1.0  # cos and sin of S = sum_{n >= m} omega_n dt
    sin_tail = 0.0
    for m in range(steps, 0, -1):
        cos_m, sin_m = traces[b, p, COS, m], traces[b, p, SIN, m]
        x_m, y_m = traces[b, p, X, m], traces[b, p, Y, m]
        # current terminal heading theta_m + S, as a unit vector
        h_x = cos_m * cos_tail - sin_m * sin_tail
        h_y = sin_m * cos_tail + cos_m * sin_tail
        c_x = target_x - x_m
        c_y = target_y - y_m
        dist = math.sqrt(c_x * c_x + c_y * c_y)
        d_x = end_x - x_m
        d_y = end_y - y_m
        tail_re = d_x * h_x + d_y * h_y  # D1 cos(beta - S)
        tail_im = d_y * h_x - d_x * h_y  # D1 sin(beta - S)
        omega_old = plans[b, p, m - 1, 1]
        ratio = tail_im / dist if dist > 0.0 else math.inf
        has_root = False
        turn = 0.0
        if abs(ratio) <= 1.0:
            root = math.sqrt(1.0 - ratio * ratio)
            along = dist * root
            faces_first = along > tail_re  # psi = angle(c) - asin(ratio)
            faces_second = -along > tail_re  # psi = angle(c) - pi + asin(ratio)
            u_x = c_x / dist
            u_y = c_y / dist
            # first root direction: u * (root - i ratio); second: -u * (root + i ratio)
            a_x = u_x * root + u_y * ratio
            a_y = u_y * root - u_x * ratio
            b_x = -(u_x * root - u_y * ratio)
            b_y = -(u_y * root + u_x * ratio)
            if faces_first:
                turn = math.atan2(h_x * a_y - h_y * a_x, h_x * a_x + h_y * a_y)
                has_root = True
            if faces_second:
                turn_second = math.atan2(h_x * b_y - h_y * b_x, h_x * b_x + h_y * b_y)
                if not has_root or abs(turn_second) < abs(turn):
                    turn = turn_second
                has_root = True
        if has_root:
            needed = omega_old + turn / dt
            if abs(needed) <= omega_max:
                plans[b, p, m - 1, 1] = needed
                return True, steps - m + 1
            wish = needed
        else:
            t_x = target_x - end_x
            t_y = target_y - end_y
            wish = omega_old + math.atan2(h_x * t_y - h_y * t_x, h_x * t_x + h_y * t_y) / dt
        sign = 1.0 if wish >= 0.0 else -1.0
        saturated = sign * omega_max
        # The tail turns about X_m by (saturated - omega_old) dt: e^{i sat dt} e^{-i omega_old dt},
        # with e^{i omega_old dt} = e^{i theta_m} e^{-i theta_{m-1}} from the rollout.
        cos_before, sin_before = traces[b, p, COS, m - 1], traces[b, p, SIN, m - 1]
        old_c = cos_m * cos_before + sin_m * sin_before
        old_s = sin_m * cos_before - cos_m * sin_before
        rot_c = cos_sat * old_c + sign * sin_sat * old_s
        rot_s = sign * sin_sat * old_c - cos_sat * old_s
        end_x = x_m + d_x * rot_c - d_y * rot_s
        end_y = y_m + d_x * rot_s + d_y * rot_c
        plans[b, p, m - 1, 1] = saturated
        cos_tail, sin_tail = (
            cos_tail * cos_sat - sign * sin_tail * sin_sat,
            sin_tail * cos_sat + sign * cos_tail * sin_sat,
        )
    return False, steps


@njit(cache=True, inline="always")
def _roll_repaired(x0, y0, theta0, cos0, sin0, plans, b, p, target_x, target_y, fixed, traces):
    """Roll plans[b, p] out into traces[b, p]; with repair on, repair it towards the target
    and redo the rollout's tail it changed. Returns ok (False with repair off).
    fixed: (repair, at_target_m, dt, omega_max, cos and sin of omega_max dt)."""
    repair, at_target_m, dt, omega_max, cos_sat, sin_sat = fixed
    _roll(x0, y0, theta0, cos0, sin0, plans, b, p, dt, traces)
    if not repair:
        return False
    good, touched = _repair(
        plans, b, p, target_x, target_y, dt, omega_max, at_target_m, traces, cos_sat, sin_sat
    )
    if touched > 0:
        _roll_tail(plans, b, p, dt, traces, plans.shape[2] - touched)
    return good


@njit(cache=True)
def repair_batch(states, plans, targets, dt, omega_max, at_target_m, ok, stages):
    """Repair plans (B, P, N, 2) in place against targets (B, 2) from states (B, 3).

    Writes ok (B, P) bool and stages (B, P) int.
    """
    batch, particles, steps = plans.shape[0], plans.shape[1], plans.shape[2]
    traces = np.empty((batch, particles, 5, steps + 1))
    rollout_batch(states, plans, dt, traces)
    cos_sat, sin_sat = math.cos(omega_max * dt), math.sin(omega_max * dt)
    for b in range(batch):
        for p in range(particles):
            good, touched = _repair(
                plans,
                b,
                p,
                targets[b, 0],
                targets[b, 1],
                dt,
                omega_max,
                at_target_m,
                traces,
                cos_sat,
                sin_sat,
            )
            ok[b, p] = good
            stages[b, p] = touched


@njit(cache=True, inline="always")
def _cost(plans, b, p, traces, row, terms):
    """J_j (5) of plans[b, p] given its rollout traces[b, p], against problem row `row` of
    terms (desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt); the sum over m runs
    left to right."""
    desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt = terms
    steps = plans.shape[2]
    width = nbr_theta.shape[1]
    total = 0.0
    e_x = e_y = e_theta = 0.0
    for m in range(1, steps + 1):
        theta = traces[b, p, THETA, m]
        z_x = gain[row] * (desired[row, m, 0] - traces[b, p, X, m])
        z_y = gain[row] * (desired[row, m, 1] - traces[b, p, Y, m])
        e_theta = mu[row] * wrap_scalar(ref_theta[row, m] - theta)
        for k in range(width):
            e_theta = e_theta + nbr_weight[row, k] * wrap_scalar(nbr_theta[row, k, m] - theta)
        c = traces[b, p, COS, m]
        s = traces[b, p, SIN, m]
        e_x = c * z_x + s * z_y
        e_y = -s * z_x + c * z_y
        running = q[0] * (e_x * e_x) + q[1] * (e_y * e_y) + q[2] * (e_theta * e_theta)
        v = plans[b, p, m - 1, 0]
        w = plans[b, p, m - 1, 1]
        running = running + r[0] * (v * v) + r[1] * (w * w)
        total += running
    return total * dt + 0.5 * (e_x * e_x + e_y * e_y + e_theta * e_theta)


@njit(cache=True)
def cost_batch(states, plans, desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt, out):
    """J_j (5) of every plan, written to out (B, P).

    states (B, 3); plans (B, P, N, 2); desired (B, N + 1, 2) X_jd; nbr_theta (B, K, N + 1);
    nbr_weight (B, K); ref_theta (B, N + 1); mu, gain (B,) with gain = N_j + mu_j;
    q (3,), r (2,) diagonals of Q and R.
    """
    batch, particles, steps = plans.shape[0], plans.shape[1], plans.shape[2]
    traces = np.empty((batch, particles, 5, steps + 1))
    terms = (desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt)
    rollout_batch(states, plans, dt, traces)
    for b in range(batch):
        for p in range(particles):
            out[b, p] = _cost(plans, b, p, traces, b, terms)


@njit(cache=True, inline="always")
def _copy_best(source, b, p, target, t_b, t_p):
    """target[t_b, t_p] = source[b, p] for (B, P, ...) arrays of the same trailing shape,
    element by element (a slice assignment would make two views)."""
    rows, cols = source.shape[2], source.shape[3]
    for i in range(rows):
        for j in range(cols):
            target[t_b, t_p, i, j] = source[b, p, i, j]


@njit(cache=True, inline="always")
def _copy_row(source, target, b):
    """target[b] = source[b] for (B, K, N, 2) arrays, element by element."""
    for k in range(source.shape[1]):
        _copy_best(source, b, k, target, b, k)


@njit(cache=True, inline="always")
def pso_move(swarm, cost, ok, random_pair, inertia, search):
    """Algorithm 1's best updates, then (9): personal bests, the global best, velocity, position.

    swarm: a KernelSwarm as a plain tuple, updated in place (position holds the evaluated
    particles on entry, rollout (B, P, 5, N + 1) their rollouts; the bests keep theirs);
    cost, ok: (B, P) of position; random_pair (B, 2, P, N, 2) R1, R2; search: a KernelSearch
    as a plain tuple (c1, c2, and the box and velocity clamp per input). The first particle
    with the lowest personal best wins ties, as np.argmin would.
    """
    (
        position,
        velocity,
        rollout,
        best_position,
        best_rollout,
        best_cost,
        best_ok,
        global_best,
        global_rollout,
        global_cost,
        global_ok,
    ) = swarm
    _, _, c1, c2, lower, upper, reach = search
    batch, particles, steps = position.shape[0], position.shape[1], position.shape[2]
    global_plans = global_best.reshape((batch, 1, steps, 2))
    global_traces = global_rollout.reshape((batch, 1, 5, steps + 1))
    # The move runs over each plan's 2N inputs as one contiguous row, with the box and clamp
    # laid out per input: a loop the compiler can vectorise, the same operations per element.
    width = 2 * steps
    flat_position = position.reshape((batch, particles, width))
    flat_velocity = velocity.reshape((batch, particles, width))
    flat_best = best_position.reshape((batch, particles, width))
    flat_random = random_pair.reshape((batch, 2, particles, width))
    flat_global = global_best.reshape((batch, width))
    lower_of, upper_of, reach_of = np.empty(width), np.empty(width), np.empty(width)
    for i in range(width):
        lower_of[i], upper_of[i], reach_of[i] = lower[i % 2], upper[i % 2], reach[i % 2]
    for b in range(batch):
        for p in range(particles):
            if cost[b, p] < best_cost[b, p]:
                best_cost[b, p] = cost[b, p]
                best_ok[b, p] = ok[b, p]
                _copy_best(position, b, p, best_position, b, p)
                _copy_best(rollout, b, p, best_rollout, b, p)
        leader = 0
        for p in range(1, particles):
            if best_cost[b, p] < best_cost[b, leader]:
                leader = p
        if best_cost[b, leader] < global_cost[b]:
            global_cost[b] = best_cost[b, leader]
            global_ok[b] = best_ok[b, leader]
            _copy_best(best_position, b, leader, global_plans, b, 0)
            _copy_best(best_rollout, b, leader, global_traces, b, 0)
        for p in range(particles):
            for i in range(width):  # i = 2 m + d over the plan's inputs, in memory order
                here = flat_position[b, p, i]
                v = (
                    inertia * flat_velocity[b, p, i]
                    + c1 * flat_random[b, 0, p, i] * (flat_best[b, p, i] - here)
                    + c2 * flat_random[b, 1, p, i] * (flat_global[b, i] - here)
                )
                v = min(max(v, -reach_of[i]), reach_of[i])
                flat_velocity[b, p, i] = v
                flat_position[b, p, i] = min(max(here + v, lower_of[i]), upper_of[i])


@njit(cache=True)
def rollout_batch(states, plans, dt, out):
    """Rollouts of plans (B, P, N, 2) from states (B, 3) into out (B, P, 5, N + 1): x, y,
    theta, cos theta, sin theta, as rollout_plan writes them."""
    for b in range(plans.shape[0]):
        x0, y0, theta0 = states[b, 0], states[b, 1], states[b, 2]
        cos0, sin0 = math.cos(theta0), math.sin(theta0)
        for p in range(plans.shape[1]):
            _roll(x0, y0, theta0, cos0, sin0, plans, b, p, dt, out)


@njit(cache=True)
def neighbourhood_batch(
    nbr_state, nbr_plans, nbr_weight, nbr_offset, ref_xy, mu, own_offset, dt, desired, nbr_theta
):
    """Roll the neighbours' plans out and reduce them to X_jd (14) and their headings.

    nbr_state (B, K, 3); nbr_plans (B, K, N, 2); nbr_weight (B, K); nbr_offset (B, K, N + 1, 2);
    ref_xy (B, N + 1, 2); mu (B,); own_offset (B, N + 1, 2); writes desired (B, N + 1, 2) and
    nbr_theta (B, K, N + 1). Neighbours are summed in slot order.
    """
    traces = np.empty((*nbr_plans.shape[:2], 5, nbr_plans.shape[2] + 1))
    terms = (nbr_state, nbr_weight, nbr_offset, ref_xy, mu, own_offset, dt)
    for b in range(nbr_plans.shape[0]):
        _neighbourhood_row(b, nbr_plans, terms, desired, nbr_theta, traces)


@njit(cache=True, inline="always")
def _neighbourhood_row(b, nbr_plans, terms, desired, nbr_theta, traces):
    """Row b of neighbourhood_batch; terms: (nbr_state, nbr_weight, nbr_offset, ref_xy, mu,
    own_offset, dt); traces: (B, K, 5, N + 1) scratch for the neighbours' rollouts."""
    nbr_state, nbr_weight, nbr_offset, ref_xy, mu, own_offset, dt = terms
    width, steps = nbr_plans.shape[1], nbr_plans.shape[2]
    gain = mu[b]
    for k in range(width):
        gain += nbr_weight[b, k]
    for m in range(steps + 1):
        desired[b, m, 0] = mu[b] * ref_xy[b, m, 0]
        desired[b, m, 1] = mu[b] * ref_xy[b, m, 1]
    for k in range(width):
        theta0 = nbr_state[b, k, 2]
        x0, y0 = nbr_state[b, k, 0], nbr_state[b, k, 1]
        _roll(x0, y0, theta0, math.cos(theta0), math.sin(theta0), nbr_plans, b, k, dt, traces)
        w = nbr_weight[b, k]
        for m in range(steps + 1):
            nbr_theta[b, k, m] = traces[b, k, THETA, m]
            desired[b, m, 0] += w * (traces[b, k, X, m] - nbr_offset[b, k, m, 0])
            desired[b, m, 1] += w * (traces[b, k, Y, m] - nbr_offset[b, k, m, 1])
    for m in range(steps + 1):
        desired[b, m, 0] = desired[b, m, 0] / gain + own_offset[b, m, 0]
        desired[b, m, 1] = desired[b, m, 1] / gain + own_offset[b, m, 1]


@njit(cache=True, inline="always")
def _same_row_bits(a, b_a, b, b_b):
    """a[b_a] and b[b_b] ((B, K, N, 2) arrays) hold the same bits: equal, no NaN, zeros of the
    same sign (-0.0 == 0.0, yet they are different inputs)."""
    for k in range(a.shape[1]):
        for m in range(a.shape[2]):
            for d in range(a.shape[3]):
                u, v = a[b_a, k, m, d], b[b_b, k, m, d]
                if u != v or (u == 0.0 and math.copysign(1.0, u) != math.copysign(1.0, v)):
                    return False
    return True


class KernelProblem(NamedTuple):
    """A step problem's arrays in the compiled kernel's order (agents.mpc.problem.StepProblem).

    states (B, 3); nbr_state (B, K, 3); nbr_weight (B, K); nbr_offset (B, K, N + 1, 2);
    ref_xy (B, N + 1, 2); ref_theta (B, N + 1); mu, gain (B,); own_offset (B, N + 1, 2);
    q (3,), r (2,); dt, omega_max: floats.
    """

    states: np.ndarray
    nbr_state: np.ndarray
    nbr_weight: np.ndarray
    nbr_offset: np.ndarray
    ref_xy: np.ndarray
    ref_theta: np.ndarray
    mu: np.ndarray
    gain: np.ndarray
    own_offset: np.ndarray
    q: np.ndarray
    r: np.ndarray
    dt: float
    omega_max: float


class KernelSearch(NamedTuple):
    """CCPSO's settings for a step: repair, at_target_m, c1, c2, and the box and velocity
    clamp lower, upper, reach (2,) per input."""

    repair: bool
    at_target_m: float
    c1: float
    c2: float
    lower: np.ndarray
    upper: np.ndarray
    reach: np.ndarray


class KernelSwarm(NamedTuple):
    """The swarm arrays the kernel updates in place (agents.mpc.ccpso.Swarm)."""

    position: np.ndarray
    velocity: np.ndarray
    rollout: np.ndarray
    best_position: np.ndarray
    best_rollout: np.ndarray
    best_cost: np.ndarray
    best_ok: np.ndarray
    global_best: np.ndarray
    global_rollout: np.ndarray
    global_cost: np.ndarray
    global_ok: np.ndarray


class KernelWork(NamedTuple):
    """What the compiled generation keeps between the calls of one swarm's step (allocated
    once per step, not per generation).

    desired (B, N + 1, 2), nbr_theta (B, K, N + 1): the neighbourhood of nbr_plans (B, K, N, 2),
    the neighbours' plans of the last call; cost (B, P); ok (B, P) bool; scratch
    (B, K, 5, N + 1) the neighbours' rollouts;
    fresh (B,) bool: the bests' costs are those against that neighbourhood (the last call
    re-costed them), so re-costing them against the same plans would give the same bits.
    """

    desired: np.ndarray
    nbr_theta: np.ndarray
    nbr_plans: np.ndarray
    cost: np.ndarray
    ok: np.ndarray
    scratch: np.ndarray
    fresh: np.ndarray


def kernel_work(batch: int, particles: int, width: int, steps: int) -> tuple:
    """Zeroed work arrays for generation_batch: a KernelWork as a plain tuple."""
    return tuple(
        KernelWork(
            np.zeros((batch, steps + 1, 2)),
            np.zeros((batch, width, steps + 1)),
            np.zeros((batch, width, steps, 2)),
            np.zeros((batch, particles)),
            np.zeros((batch, particles), dtype=np.bool_),
            np.zeros((batch, width, 5, steps + 1)),
            np.zeros(batch, dtype=np.bool_),
        )
    )


@njit(cache=True, nogil=True)
def generation_batch(problem, search, swarm, nbr_plans, random_pair, inertia, reevaluate, work):
    """One CCPSO generation of a batch in one call (agents.mpc.ccpso.run_generation): the
    numbers of neighbourhood_batch, repair_batch, cost_batch (of the particles and of the
    bests) and pso_move called one by one, without a return to the interpreter between them
    (a repaired plan's rollout is redone only from the first omega the repair changed).

    problem, search, swarm, work: plain tuples in the field order of KernelProblem,
    KernelSearch, KernelSwarm and KernelWork (a named tuple costs the dispatcher twice as much
    to type, every call); the swarm's and work's arrays are updated in place, and work belongs
    to this swarm and step. nbr_plans (B, K, N, 2); random_pair (B, 2, P, N, 2); reevaluate:
    re-cost the personal and global bests against this generation's neighbours (a best's
    rollout is kept with it, so that is the cost sum alone). A row whose neighbours' plans are
    the last call's, bit for bit, after a call that re-costed its bests, keeps its
    neighbourhood and its bests' costs: recomputing them would give the same bits.
    """
    (
        states,
        nbr_state,
        nbr_weight,
        nbr_offset,
        ref_xy,
        ref_theta,
        mu,
        gain,
        own_offset,
        q,
        r,
        dt,
        omega_max,
    ) = problem
    (
        position,
        _velocity,
        rollout,
        best_position,
        best_rollout,
        best_cost,
        _best_ok,
        global_best,
        global_rollout,
        global_cost,
        _global_ok,
    ) = swarm
    desired, nbr_theta, last_nbr, cost, ok, scratch, fresh = work
    batch, particles, steps = position.shape[0], position.shape[1], position.shape[2]
    near = (nbr_state, nbr_weight, nbr_offset, ref_xy, mu, own_offset, dt)
    terms = (desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt)
    fixed = (
        search[0],
        search[1],
        dt,
        omega_max,
        math.cos(omega_max * dt),
        math.sin(omega_max * dt),
    )
    global_plans = global_best.reshape((batch, 1, steps, 2))
    global_traces = global_rollout.reshape((batch, 1, 5, steps + 1))
    for b in range(batch):
        same = reevaluate and fresh[b] and _same_row_bits(nbr_plans, b, last_nbr, b)
        if not same:
            _neighbourhood_row(b, nbr_plans, near, desired, nbr_theta, scratch)
            _copy_row(nbr_plans, last_nbr, b)
        target_x, target_y = desired[b, steps, 0], desired[b, steps, 1]
        x0, y0, theta0 = states[b, 0], states[b, 1], states[b, 2]
        cos0, sin0 = math.cos(theta0), math.sin(theta0)
        for p in range(particles):
            ok[b, p] = _roll_repaired(
                x0, y0, theta0, cos0, sin0, position, b, p, target_x, target_y, fixed, rollout
            )
            cost[b, p] = _cost(position, b, p, rollout, b, terms)
        if reevaluate and not same:
            for p in range(particles):
                best_cost[b, p] = _cost(best_position, b, p, best_rollout, b, terms)
            global_cost[b] = _cost(global_plans, b, 0, global_traces, b, terms)
        fresh[b] = reevaluate
    pso_move(swarm, cost, ok, random_pair, inertia, search)
