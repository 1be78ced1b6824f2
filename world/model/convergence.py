"""The convergence criterion of the core issue: e(t) <= 0.05 throughout every judged window."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from world.model.scenario import Scenario

THRESHOLD = 0.05
WINDOW_S = 5.0
# Window edges are compared with sample times t_k = k dt, which carry round-off.
_TIME_SLACK_S = 1e-9


@dataclass(frozen=True)
class Convergence:
    """How e(t) did in the judged windows, W of them.

    windows: (W, 2) [start_s, end_s]; window_mean, window_max: (W,) e(t) over each window's
    samples (ends included); mean, max: the same over all judged samples pooled;
    converged: every window's max <= threshold.
    """

    windows: np.ndarray
    window_mean: np.ndarray
    window_max: np.ndarray
    mean: float
    max: float
    converged: bool


def judged_windows(
    switch_times_s: Sequence[float],
    duration_s: float,
    horizon_s: float,
    window_s: float = WINDOW_S,
) -> np.ndarray:
    """The windows in which e(t) must be small: (W, 2) [start_s, end_s], in time order.

    One window of window_s ends one horizon before each formation switch (the controller sees a
    switch a horizon ahead, so e(t) may rise from then on); switches at t <= 0 or whose window
    ends after the run are skipped. The last window_s of the run is always judged. Starts are
    clipped at 0.
    """
    ends = [s - horizon_s for s in switch_times_s if s > 0 and 0 < s - horizon_s <= duration_s]
    ends.append(duration_s)
    return np.array([[max(0.0, end - window_s), end] for end in ends])


def judge_error(
    t_s: np.ndarray, error: np.ndarray, windows: np.ndarray, threshold: float = THRESHOLD
) -> Convergence:
    """Judge e(t): t_s, error (T,) samples; windows (W, 2) from judged_windows."""
    inside = [
        (t_s >= start - _TIME_SLACK_S) & (t_s <= end + _TIME_SLACK_S) for start, end in windows
    ]
    window_mean = np.array([error[mask].mean() for mask in inside])
    window_max = np.array([error[mask].max() for mask in inside])
    pooled = error[np.logical_or.reduce(inside)]
    return Convergence(
        windows=windows,
        window_mean=window_mean,
        window_max=window_max,
        mean=float(pooled.mean()),
        max=float(pooled.max()),
        converged=bool(np.all(window_max <= threshold)),
    )


def scenario_windows(scenario: Scenario, window_s: float = WINDOW_S) -> np.ndarray:
    """judged_windows of a scenario: its formation switches, run length and horizon T."""
    return judged_windows(
        [phase.start_s for phase in scenario.formation],
        scenario.step_count * scenario.run.dt_s,
        scenario.mpc.horizon_steps * scenario.run.dt_s,
        window_s,
    )


def judge_run(scenario: Scenario, error: np.ndarray, threshold: float = THRESHOLD) -> Convergence:
    """Judge a run's e(t) (K + 1,), sampled at t_k = k dt, by the scenario's windows."""
    t_s = np.arange(len(error)) * scenario.run.dt_s
    return judge_error(t_s, error, scenario_windows(scenario), threshold)


def reach_times(
    t_s: np.ndarray, error: np.ndarray, starts_s: Sequence[float], threshold: float = THRESHOLD
) -> np.ndarray:
    """How fast e(t) falls: for each formation phase start s (P,), the time from s to the first
    sample t >= s with e(t) <= threshold (NaN if none, or if s is after the run). -> (P,) s."""
    out = np.full(len(starts_s), np.nan)
    for i, start in enumerate(starts_s):
        below = (t_s >= start - _TIME_SLACK_S) & (error <= threshold)
        if below.any():
            out[i] = t_s[np.argmax(below)] - start
    return out


def scenario_reach_times(
    scenario: Scenario, error: np.ndarray, threshold: float = THRESHOLD
) -> np.ndarray:
    """reach_times of a run's e(t) (K + 1,) for each formation phase that starts in the run."""
    t_s = np.arange(len(error)) * scenario.run.dt_s
    starts = [p.start_s for p in scenario.formation if p.start_s < t_s[-1]]
    return reach_times(t_s, error, starts, threshold)


SETTLE_S = 10.0


def settled_max(
    t_s: np.ndarray, error: np.ndarray, starts_s: Sequence[float], ends_s: Sequence[float]
) -> np.ndarray:
    """A stricter look than the windows: max e(t) over [start + SETTLE_S, end] of each phase
    (P,), i.e. everywhere once a phase has had SETTLE_S to form. NaN for an empty span."""
    out = np.full(len(starts_s), np.nan)
    for i, (start, end) in enumerate(zip(starts_s, ends_s, strict=True)):
        span = (t_s >= start + SETTLE_S - _TIME_SLACK_S) & (t_s <= end + _TIME_SLACK_S)
        if span.any():
            out[i] = error[span].max()
    return out


def scenario_settled_max(scenario: Scenario, error: np.ndarray) -> np.ndarray:
    """settled_max for each phase that starts in the run; a phase ends one horizon T before
    the next switch (the controller sees it coming), the last one at the end of the run."""
    t_s = np.arange(len(error)) * scenario.run.dt_s
    horizon_s = scenario.mpc.horizon_steps * scenario.run.dt_s
    starts = [p.start_s for p in scenario.formation if p.start_s < t_s[-1]]
    ends = [min(nxt - horizon_s, t_s[-1]) for nxt in [*starts[1:], t_s[-1] + horizon_s]]
    return settled_max(t_s, error, starts, ends)


# Settled (issue 17's bar, stricter than converged): in every judged window e(t) stays below
# SETTLED_ERROR and the applied inputs hold still on average (no chatter).
SETTLED_ERROR = 0.005
SETTLED_V_CHANGE_MPS = 0.01
SETTLED_OMEGA_CHANGE_RADPS = 0.05


@dataclass(frozen=True)
class Settling:
    """How still the run was in the judged windows, W of them.

    error_max: (W,) max e(t) over each window's samples (ends included); v_change,
    omega_change: (W,) mean |v_k - v_(k-1)|, |omega_k - omega_(k-1)| over the robots and the
    steps with t_k in [start, end) (the input at a window's end already answers what follows);
    settled: every window within SETTLED_ERROR, SETTLED_V_CHANGE_MPS, SETTLED_OMEGA_CHANGE_RADPS.
    """

    windows: np.ndarray
    error_max: np.ndarray
    v_change: np.ndarray
    omega_change: np.ndarray
    settled: bool


def window_steps(scenario: Scenario, step_count: int) -> np.ndarray:
    """(W, step_count) whether step k's t_k lies in each judged window [start, end): the steps
    whose inputs (and per-step diagnostics) a window judges."""
    t_s = np.arange(step_count) * scenario.run.dt_s
    windows = scenario_windows(scenario).reshape(-1, 2)
    return (t_s >= windows[:, :1] - _TIME_SLACK_S) & (t_s < windows[:, 1:] - _TIME_SLACK_S)


def judge_settling(
    scenario: Scenario, error: np.ndarray, v_change: np.ndarray, omega_change: np.ndarray
) -> Settling:
    """Judge a run: error (K + 1,) e(t_k); v_change, omega_change (K, M) the record's
    input_change_v_mps and input_change_omega_radps."""
    windows = scenario_windows(scenario)
    dt_s = scenario.run.dt_s
    t_error = np.arange(len(error)) * dt_s
    error_max, v_mean, omega_mean = [], [], []
    for (start, end), steps in zip(windows, window_steps(scenario, len(v_change)), strict=True):
        samples = (t_error >= start - _TIME_SLACK_S) & (t_error <= end + _TIME_SLACK_S)
        error_max.append(error[samples].max() if samples.any() else np.nan)
        v_mean.append(v_change[steps].mean() if steps.any() else np.nan)
        omega_mean.append(omega_change[steps].mean() if steps.any() else np.nan)
    error_max, v_mean, omega_mean = np.array(error_max), np.array(v_mean), np.array(omega_mean)
    settled = bool(
        np.all(error_max <= SETTLED_ERROR)
        and np.all(v_mean <= SETTLED_V_CHANGE_MPS)
        and np.all(omega_mean <= SETTLED_OMEGA_CHANGE_RADPS)
    )
    return Settling(windows, error_max, v_mean, omega_mean, settled)
