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
from numba import njit

_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI


@njit(cache=True, inline="always")
def wrap_scalar(angle: float) -> float:
    """Wrap to (-pi, pi] (a multiply, not a divide: this runs 30 times per plan)."""
    return angle - _TWO_PI * math.ceil((angle - math.pi) * _INV_TWO_PI)


@njit(cache=True)
def rollout_plan(state, plan, dt, x, y, theta, cos_theta, sin_theta):
    """Euler rollout of one plan (N, 2) into x, y, theta, cos theta, sin theta (N + 1,)."""
    steps = plan.shape[0]
    x[0] = state[0]
    y[0] = state[1]
    theta[0] = state[2]
    for m in range(steps):
        cos_theta[m] = math.cos(theta[m])
        sin_theta[m] = math.sin(theta[m])
        theta[m + 1] = theta[m] + plan[m, 1] * dt
        x[m + 1] = x[m] + plan[m, 0] * dt * cos_theta[m]
        y[m + 1] = y[m] + plan[m, 0] * dt * sin_theta[m]
    cos_theta[steps] = math.cos(theta[steps])
    sin_theta[steps] = math.sin(theta[steps])


@njit(cache=True)
def _rollout_from(state, cos0, sin0, plan, dt, x, y, theta, cos_theta, sin_theta):
    """rollout_plan's numbers, given cos and sin of state[2] (the same for every particle of a
    step), with the running values in registers: the same operations in the same order."""
    steps = plan.shape[0]
    x_m, y_m, theta_m, c, s = state[0], state[1], state[2], cos0, sin0
    x[0] = x_m
    y[0] = y_m
    theta[0] = theta_m
    cos_theta[0] = c
    sin_theta[0] = s
    for m in range(steps):
        v = plan[m, 0]
        theta_m = theta_m + plan[m, 1] * dt
        x_m = x_m + v * dt * c
        y_m = y_m + v * dt * s
        c = math.cos(theta_m)
        s = math.sin(theta_m)
        theta[m + 1] = theta_m
        x[m + 1] = x_m
        y[m + 1] = y_m
        cos_theta[m + 1] = c
        sin_theta[m + 1] = s


@njit(cache=True)
def _rollout_tail(plan, dt, x, y, theta, cos_theta, sin_theta, first):
    """Redo a rollout after plan[first, 1] changed: theta from first + 1 on, x, y from first + 2.

    The same operations as rollout_plan, so the numbers are those of a rollout from scratch.
    """
    steps = plan.shape[0]
    for m in range(first, steps):
        theta[m + 1] = theta[m] + plan[m, 1] * dt
        cos_theta[m + 1] = math.cos(theta[m + 1])
        sin_theta[m + 1] = math.sin(theta[m + 1])
        if m + 1 < steps:
            x[m + 2] = x[m + 1] + plan[m + 1, 0] * dt * cos_theta[m + 1]
            y[m + 2] = y[m + 1] + plan[m + 1, 0] * dt * sin_theta[m + 1]


@njit(cache=True)
def _scratch(steps):
    return np.empty((5, steps + 1))


@njit(cache=True)
def _repair_one(plan, target, dt, omega_max, at_target_m, x, y, cos_theta, sin_theta):
    """Repair plan (N, 2) in place, given its rollout; returns (ok, stages)."""
    return _repair_turned(
        plan,
        target,
        dt,
        omega_max,
        at_target_m,
        x,
        y,
        cos_theta,
        sin_theta,
        math.cos(omega_max * dt),
        math.sin(omega_max * dt),
    )


@njit(cache=True)
def _repair_turned(
    plan, target, dt, omega_max, at_target_m, x, y, cos_theta, sin_theta, cos_sat, sin_sat
):
    """_repair_one with cos and sin of omega_max dt given (once per generation, not per plan).

    See repair_plans_numpy for the geometry. Angles are handled as unit vectors: the turn to a
    root is one atan2 of (cross, dot) with the current heading, and the tail turns by products
    with cos/sin the rollout already has. Only omega_{N - stages} .. omega_{N-1} change.
    """
    steps = plan.shape[0]
    end_x = x[steps]
    end_y = y[steps]
    if math.hypot(target[0] - end_x, target[1] - end_y) <= at_target_m:
        return True, 0
    cos_tail = 1.0  # cos and sin of S = sum_{n >= m} omega_n dt
    sin_tail = 0.0
    for m in range(steps, 0, -1):
        # current terminal heading theta_m + S, as a unit vector
        h_x = cos_theta[m] * cos_tail - sin_theta[m] * sin_tail
        h_y = sin_theta[m] * cos_tail + cos_theta[m] * sin_tail
        c_x = target[0] - x[m]
        c_y = target[1] - y[m]
        dist = math.sqrt(c_x * c_x + c_y * c_y)
        d_x = end_x - x[m]
        d_y = end_y - y[m]
        tail_re = d_x * h_x + d_y * h_y  # D1 cos(beta - S)
        tail_im = d_y * h_x - d_x * h_y  # D1 sin(beta - S)
        omega_old = plan[m - 1, 1]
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
                plan[m - 1, 1] = needed
                return True, steps - m + 1
            wish = needed
        else:
            t_x = target[0] - end_x
            t_y = target[1] - end_y
            wish = omega_old + math.atan2(h_x * t_y - h_y * t_x, h_x * t_x + h_y * t_y) / dt
        sign = 1.0 if wish >= 0.0 else -1.0
        saturated = sign * omega_max
        # The tail turns about X_m by (saturated - omega_old) dt: e^{i sat dt} e^{-i omega_old dt},
        # with e^{i omega_old dt} = e^{i theta_m} e^{-i theta_{m-1}} from the rollout.
        old_c = cos_theta[m] * cos_theta[m - 1] + sin_theta[m] * sin_theta[m - 1]
        old_s = sin_theta[m] * cos_theta[m - 1] - cos_theta[m] * sin_theta[m - 1]
        rot_c = cos_sat * old_c + sign * sin_sat * old_s
        rot_s = sign * sin_sat * old_c - cos_sat * old_s
        end_x = x[m] + d_x * rot_c - d_y * rot_s
        end_y = y[m] + d_x * rot_s + d_y * rot_c
        plan[m - 1, 1] = saturated
        cos_tail, sin_tail = (
            cos_tail * cos_sat - sign * sin_tail * sin_sat,
            sin_tail * cos_sat + sign * cos_tail * sin_sat,
        )
    return False, steps


@njit(cache=True)
def repair_batch(states, plans, targets, dt, omega_max, at_target_m, ok, stages):
    """Repair plans (B, P, N, 2) in place against targets (B, 2) from states (B, 3).

    Writes ok (B, P) bool and stages (B, P) int.
    """
    batch, particles, steps = plans.shape[0], plans.shape[1], plans.shape[2]
    work = _scratch(steps)
    x, y, theta, cos_theta, sin_theta = work[0], work[1], work[2], work[3], work[4]
    for b in range(batch):
        for p in range(particles):
            rollout_plan(states[b], plans[b, p], dt, x, y, theta, cos_theta, sin_theta)
            good, touched = _repair_one(
                plans[b, p], targets[b], dt, omega_max, at_target_m, x, y, cos_theta, sin_theta
            )
            ok[b, p] = good
            stages[b, p] = touched


@njit(cache=True)
def _cost_one(
    plan,
    x,
    y,
    theta,
    cos_theta,
    sin_theta,
    b,
    desired,
    nbr_theta,
    nbr_weight,
    ref_theta,
    mu,
    gain,
    q,
    r,
    dt,
):
    """J_j (5) of one plan of batch row b, given its rollout; the sum over m runs left to right."""
    steps = plan.shape[0]
    width = nbr_theta.shape[1]
    total = 0.0
    e_x = e_y = e_theta = 0.0
    for m in range(1, steps + 1):
        z_x = gain[b] * (desired[b, m, 0] - x[m])
        z_y = gain[b] * (desired[b, m, 1] - y[m])
        e_theta = mu[b] * wrap_scalar(ref_theta[b, m] - theta[m])
        for k in range(width):
            e_theta = e_theta + nbr_weight[b, k] * wrap_scalar(nbr_theta[b, k, m] - theta[m])
        c = cos_theta[m]
        s = sin_theta[m]
        e_x = c * z_x + s * z_y
        e_y = -s * z_x + c * z_y
        running = q[0] * (e_x * e_x) + q[1] * (e_y * e_y) + q[2] * (e_theta * e_theta)
        v = plan[m - 1, 0]
        w = plan[m - 1, 1]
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
    work = _scratch(steps)
    x, y, theta, cos_theta, sin_theta = work[0], work[1], work[2], work[3], work[4]
    terms = (desired, nbr_theta, nbr_weight, ref_theta, mu, gain, q, r, dt)
    for b in range(batch):
        for p in range(particles):
            plan = plans[b, p]
            rollout_plan(states[b], plan, dt, x, y, theta, cos_theta, sin_theta)
            out[b, p] = _cost_one(plan, x, y, theta, cos_theta, sin_theta, b, *terms)


@njit(cache=True)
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
    for b in range(batch):
        for p in range(particles):
            if cost[b, p] < best_cost[b, p]:
                best_cost[b, p] = cost[b, p]
                best_ok[b, p] = ok[b, p]
                best_position[b, p] = position[b, p]
                best_rollout[b, p] = rollout[b, p]
        leader = 0
        for p in range(1, particles):
            if best_cost[b, p] < best_cost[b, leader]:
                leader = p
        if best_cost[b, leader] < global_cost[b]:
            global_cost[b] = best_cost[b, leader]
            global_ok[b] = best_ok[b, leader]
            global_best[b] = best_position[b, leader]
            global_rollout[b] = best_rollout[b, leader]
        for p in range(particles):
            for m in range(steps):
                for d in range(2):
                    here = position[b, p, m, d]
                    v = (
                        inertia * velocity[b, p, m, d]
                        + c1 * random_pair[b, 0, p, m, d] * (best_position[b, p, m, d] - here)
                        + c2 * random_pair[b, 1, p, m, d] * (global_best[b, m, d] - here)
                    )
                    v = min(max(v, -reach[d]), reach[d])
                    velocity[b, p, m, d] = v
                    position[b, p, m, d] = min(max(here + v, lower[d]), upper[d])


@njit(cache=True)
def rollout_batch(states, plans, dt, out):
    """Rollouts of plans (B, P, N, 2) from states (B, 3) into out (B, P, 5, N + 1): x, y,
    theta, cos theta, sin theta, as rollout_plan writes them."""
    for b in range(plans.shape[0]):
        for p in range(plans.shape[1]):
            work = out[b, p]
            rollout_plan(states[b], plans[b, p], dt, work[0], work[1], work[2], work[3], work[4])


@njit(cache=True)
def neighbourhood_batch(
    nbr_state, nbr_plans, nbr_weight, nbr_offset, ref_xy, mu, own_offset, dt, desired, nbr_theta
):
    """Roll the neighbours' plans out and reduce them to X_jd (14) and their headings.

    nbr_state (B, K, 3); nbr_plans (B, K, N, 2); nbr_weight (B, K); nbr_offset (B, K, N + 1, 2);
    ref_xy (B, N + 1, 2); mu (B,); own_offset (B, N + 1, 2); writes desired (B, N + 1, 2) and
    nbr_theta (B, K, N + 1). Neighbours are summed in slot order.
    """
    work = _scratch(nbr_plans.shape[2])
    terms = (nbr_state, nbr_weight, nbr_offset, ref_xy, mu, own_offset, dt)
    for b in range(nbr_plans.shape[0]):
        _neighbourhood_row(b, nbr_plans, terms, desired, nbr_theta, work)


@njit(cache=True)
def _neighbourhood_row(b, nbr_plans, terms, desired, nbr_theta, work):
    """Row b of neighbourhood_batch; terms: (nbr_state, nbr_weight, nbr_offset, ref_xy, mu,
    own_offset, dt); work: (5, N + 1) scratch."""
    nbr_state, nbr_weight, nbr_offset, ref_xy, mu, own_offset, dt = terms
    width, steps = nbr_plans.shape[1], nbr_plans.shape[2]
    x, y, theta, cos_theta, sin_theta = work[0], work[1], work[2], work[3], work[4]
    gain = mu[b]
    for k in range(width):
        gain += nbr_weight[b, k]
    for m in range(steps + 1):
        desired[b, m, 0] = mu[b] * ref_xy[b, m, 0]
        desired[b, m, 1] = mu[b] * ref_xy[b, m, 1]
    for k in range(width):
        rollout_plan(nbr_state[b, k], nbr_plans[b, k], dt, x, y, theta, cos_theta, sin_theta)
        w = nbr_weight[b, k]
        for m in range(steps + 1):
            nbr_theta[b, k, m] = theta[m]
            desired[b, m, 0] += w * (x[m] - nbr_offset[b, k, m, 0])
            desired[b, m, 1] += w * (y[m] - nbr_offset[b, k, m, 1])
    for m in range(steps + 1):
        desired[b, m, 0] = desired[b, m, 0] / gain + own_offset[b, m, 0]
        desired[b, m, 1] = desired[b, m, 1] / gain + own_offset[b, m, 1]


@njit(cache=True)
def _same_bits(a, b):
    """a and b (same shape, C-contiguous) hold the same bits: equal, no NaN, zeros of the same
    sign (-0.0 == 0.0, yet they are different inputs)."""
    flat_a, flat_b = a.ravel(), b.ravel()
    for i in range(flat_a.size):
        u, v = flat_a[i], flat_b[i]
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
    the neighbours' plans of the last call; cost (B, P); ok (B, P) bool; scratch (5, N + 1);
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
            np.zeros((5, steps + 1)),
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
    repair, at_target_m = search[0], search[1]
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
    cos_sat = math.cos(omega_max * dt)
    sin_sat = math.sin(omega_max * dt)
    for b in range(batch):
        same = reevaluate and fresh[b] and _same_bits(nbr_plans[b], last_nbr[b])
        if not same:
            _neighbourhood_row(b, nbr_plans, near, desired, nbr_theta, scratch)
            last_nbr[b] = nbr_plans[b]
        target = desired[b, steps]
        cos0 = math.cos(states[b, 2])
        sin0 = math.sin(states[b, 2])
        for p in range(particles):
            plan = position[b, p]
            work_p = rollout[b, p]
            x, y, theta, cos_theta, sin_theta = (
                work_p[0],
                work_p[1],
                work_p[2],
                work_p[3],
                work_p[4],
            )
            _rollout_from(states[b], cos0, sin0, plan, dt, x, y, theta, cos_theta, sin_theta)
            ok[b, p] = False
            if repair:
                good, touched = _repair_turned(
                    plan,
                    target,
                    dt,
                    omega_max,
                    at_target_m,
                    x,
                    y,
                    cos_theta,
                    sin_theta,
                    cos_sat,
                    sin_sat,
                )
                ok[b, p] = good
                if touched > 0:
                    _rollout_tail(plan, dt, x, y, theta, cos_theta, sin_theta, steps - touched)
            cost[b, p] = _cost_one(plan, x, y, theta, cos_theta, sin_theta, b, *terms)
        if reevaluate and not same:
            for p in range(particles):
                work_p = best_rollout[b, p]
                best_cost[b, p] = _cost_one(
                    best_position[b, p],
                    work_p[0],
                    work_p[1],
                    work_p[2],
                    work_p[3],
                    work_p[4],
                    b,
                    *terms,
                )
            work_p = global_rollout[b]
            global_cost[b] = _cost_one(
                global_best[b], work_p[0], work_p[1], work_p[2], work_p[3], work_p[4], b, *terms
            )
        fresh[b] = reevaluate
    pso_move(swarm, cost, ok, random_pair, inertia, search)
