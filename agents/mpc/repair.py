"""The repair (13)-(16), Fig. 2: make a plan's terminal lateral error e_jy(t_k + T) zero.

Positions are complex numbers x + iy, so rotating the rigid tail of a plan is one product.
Vectorised over any leading axes; the only loop is backwards over the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.mpc.kernels import repair_batch
from world.model.unicycle import predict_euler, wrap_angle

AT_TARGET_M = 1e-9


@dataclass(frozen=True)
class RepairResult:
    """plans: (..., N, 2) repaired (or, where ok is False, saturated) plans; ok: (...,) bool;
    stages: (...,) how many omegas, counted from the end, the repair touched (0: already fine).
    """

    plans: np.ndarray
    ok: np.ndarray
    stages: np.ndarray


def repair_plans(
    state: np.ndarray,
    plans: np.ndarray,
    target_xy: np.ndarray,
    dt_s: float,
    omega_max_radps: float,
    *,
    at_target_m: float = AT_TARGET_M,
) -> RepairResult:
    """Compiled repair of plans (B, P, N, 2) from states (B, 3) towards targets (B, 2).

    The same result as repair_plans_numpy to round-off; the plans are copied, not changed.
    """
    out = np.array(plans, dtype=float, order="C", copy=True)
    ok = np.empty(out.shape[:2], dtype=bool)
    stages = np.empty(out.shape[:2], dtype=np.int64)
    repair_batch(
        np.ascontiguousarray(state, dtype=float),
        out,
        np.ascontiguousarray(target_xy, dtype=float),
        float(dt_s),
        float(omega_max_radps),
        float(at_target_m),
        ok,
        stages,
    )
    return RepairResult(plans=out, ok=ok, stages=stages)


def repair_plans_numpy(
    state: np.ndarray,
    plans: np.ndarray,
    target_xy: np.ndarray,
    dt_s: float,
    omega_max_radps: float,
    *,
    at_target_m: float = AT_TARGET_M,
) -> RepairResult:
    """Repair the angular inputs of plans so the terminal heading points at the target.

    The vectorised reference (masks over every leading axis, a loop over the horizon only);
    repair_plans runs the same steps compiled, one plan at a time.

    state: (..., 3) current state, broadcast against plans' leading axes;
    plans: (..., N, 2) [v_mps, omega_radps]; target_xy: (..., 2) X_jd at t_k + T.

    Stage m (N down to 1) keeps omega_m..omega_{N-1} and chooses theta_m through omega_{m-1}.
    The tail X_m..X_N is rigid and turns about X_m with theta_m, so the condition
    e_y = 0 reads |c| sin(angle(c) - psi) = D1 sin(beta - S) for the new terminal heading psi,
    c = X_jd - X_m. Of its two roots the one that faces X_jd, nearest the current heading, is
    kept; if it needs |omega_{m-1}| > omega_max (or there is none) omega_{m-1} is saturated
    towards it and the repair steps back. A plan whose terminal point already is the target
    satisfies e_y = 0 for any heading and is left alone.
    """
    lead = plans.shape[:-2]
    steps = plans.shape[-2]
    state = np.broadcast_to(state, (*lead, 3))
    x, y, theta = predict_euler(state, plans, dt_s)
    pos = x + 1j * y  # (..., N + 1)
    target = np.broadcast_to(target_xy[..., 0] + 1j * target_xy[..., 1], lead)
    to_target = target[..., None] - pos  # c at each stage
    dist = np.abs(to_target)
    bearing = np.angle(to_target)

    omega = plans[..., 1].copy()
    end = pos[..., -1].copy()  # current terminal position
    tail_turn = np.zeros(lead)  # S = sum_{n >= m} omega_n dt
    pending = dist[..., -1] > at_target_m
    ok = ~pending
    stages = np.zeros(lead, dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for m in range(steps, 0, -1):
            if not pending.any():
                break
            heading = theta[..., m] + tail_turn  # current theta_N
            tail = (end - pos[..., m]) * np.exp(-1j * heading)  # D1 e^{i(beta - S)}
            ratio = tail.imag / dist[..., m]
            half = np.arcsin(np.clip(ratio, -1.0, 1.0))
            along = dist[..., m] * np.cos(half)
            faces_first = along > tail.real  # root psi = bearing - half
            faces_second = -along > tail.real  # root psi = bearing - pi + half
            offset = bearing[..., m] - heading
            turn_first = wrap_angle(offset - half)
            turn_second = wrap_angle(offset + half - np.pi)
            use_first = faces_first & (~faces_second | (np.abs(turn_first) <= np.abs(turn_second)))
            turn = np.where(use_first, turn_first, turn_second)
            has_root = (np.abs(ratio) <= 1.0) & (faces_first | faces_second)
            needed = omega[..., m - 1] + turn / dt_s
            solved = pending & has_root & (np.abs(needed) <= omega_max_radps)
            failed = pending & ~solved
            # No feasible root here: turn as hard as allowed towards it (or towards X_jd).
            towards = wrap_angle(np.angle(target - end) - heading)
            wish = np.where(has_root, needed, omega[..., m - 1] + towards / dt_s)
            saturated = np.copysign(omega_max_radps, wish)
            new = np.where(solved, needed, np.where(failed, saturated, omega[..., m - 1]))
            rotation = np.exp(1j * (saturated - omega[..., m - 1]) * dt_s)
            end = np.where(failed, pos[..., m] + (end - pos[..., m]) * rotation, end)
            tail_turn = tail_turn + new * dt_s
            omega[..., m - 1] = new
            stages = stages + pending
            ok = ok | solved
            pending = failed
    repaired = np.stack([plans[..., 0], omega], axis=-1)
    return RepairResult(plans=repaired, ok=ok, stages=stages)
