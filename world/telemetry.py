"""What an observer (the Rerun logger, a progress display) learns about each control step."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from world.record import RunRecord


@dataclass(frozen=True)
class StepTelemetry:
    """Control step k of a run, M robots, horizon N, L generations.

    t_s: t_k; states: (M, 3) true states at t_k; inputs: (M, 2) applied over [t_k, t_k + dt);
    plans: (M, N, 2) each robot's final plan; repaired: (M,) bool; terminal_residual,
    opening_residual: (M,) |e_jy(t_k + T)| of the plan and of the unrepaired opening plan;
    generations: (M,) int; cost_history: (M, L) global-best cost per generation (NaN past the
    last); deadline_met, input_missing: (M,) bool; stale_bests: (M,) int; refined: (M,) bool,
    the applied plan is the agent's refinement (record.refined); compute_s: (M,).
    """

    k: int
    t_s: float
    states: np.ndarray
    inputs: np.ndarray
    plans: np.ndarray
    repaired: np.ndarray
    terminal_residual: np.ndarray
    opening_residual: np.ndarray
    generations: np.ndarray
    cost_history: np.ndarray
    deadline_met: np.ndarray
    input_missing: np.ndarray
    stale_bests: np.ndarray
    refined: np.ndarray
    compute_s: np.ndarray


def telemetry_from_record(record: RunRecord, k: int) -> StepTelemetry:
    """Step k of a finished run, as it was reported live."""
    return StepTelemetry(
        k=k,
        t_s=float(record.t[k]),
        states=record.states[k],
        inputs=record.inputs[k],
        plans=record.plans[k],
        repaired=record.repaired[k],
        terminal_residual=record.terminal_residual[k],
        opening_residual=record.opening_residual[k],
        generations=record.generations[k],
        cost_history=record.cost_history[k],
        deadline_met=record.deadline_met[k],
        input_missing=record.input_missing[k],
        stale_bests=record.stale_bests[k],
        refined=record.refined[k],
        compute_s=record.compute_s[k],
    )
