"""A campaign's summary: one row per run and one per case, every number recomputable from the
records (wall and CPU time aside: a record holds only the optimiser's compute_s), and the
figures of Section IV."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from scripts.campaign_cases import CASES, FIG5_CASES, LABELS, REPAIR_CASES, SQP_PAIR
from world.model.convergence import (
    THRESHOLD,
    judge_run,
    judge_settling,
    scenario_reach_times,
    scenario_settled_max,
    scenario_windows,
    window_steps,
)
from world.model.record import RunRecord


class RunTimes(Protocol):
    """What a finished task says about its run besides the record (scripts.experiment.TaskDone)."""

    wall_s: float
    cpu_s: float


def run_row(case: str, record: RunRecord, done: RunTimes | None) -> dict[str, Any]:
    scenario = record.resolved_scenario()
    judged = judge_run(scenario, record.error)
    still = judge_settling(
        scenario, record.error, record.input_change_v_mps, record.input_change_omega_radps
    )
    gaps = record.nash_gap[np.isfinite(record.nash_gap)]
    judged_gaps = record.nash_gap[window_steps(scenario, len(record.nash_gap)).any(axis=0)]
    judged_gaps = judged_gaps[np.isfinite(judged_gaps)]
    return {
        "case": case,
        "seed": scenario.run.seed,
        "E_T": float(record.E_T),
        "converged": judged.converged,
        "window_mean": judged.mean,
        "window_max": judged.max,
        "final_error": float(record.error[-1]),
        # issue 17's bar: e(t) <= 0.005 and the inputs still, in every judged window
        "settled": still.settled,
        "settle_error_max": float(np.nanmax(still.error_max)),
        "v_change_max": float(np.nanmax(still.v_change)),
        "omega_change_max": float(np.nanmax(still.omega_change)),
        "min_distance_m": float(np.nanmin(record.min_distance_m, initial=np.inf)),
        "nash_gap_mean": float(gaps.mean()) if gaps.size else None,
        # in the judged windows (half-open, as the input changes): the settled game
        "nash_gap_judged": float(judged_gaps.mean()) if judged_gaps.size else None,
        "plan_inconsistency": plan_inconsistency(record.plans),
        "reach_s": [  # None: never reached (JSON has no NaN)
            float(v) if math.isfinite(v) else None
            for v in scenario_reach_times(scenario, record.error)
        ],
        "settled_max": [
            float(v) if math.isfinite(v) else None
            for v in scenario_settled_max(scenario, record.error)
        ],
        "wall_s": None if done is None else done.wall_s,
        "cpu_s": None if done is None else done.cpu_s,
    }


def plan_inconsistency(plans: np.ndarray) -> float:
    """Mean |omega| of plan_(k+1)[m] - plan_k[m + 1] over robots, steps and m, plans (K, M, N, 2):
    how far what a robot announced it would do next is from what it then planned."""
    if len(plans) < 2 or plans.shape[2] < 2:
        return 0.0
    return float(np.abs(plans[1:, :, :-1, 1] - plans[:-1, :, 1:, 1]).mean())


def case_summary(
    case: str,
    records: list[RunRecord],
    dones: list[RunTimes | None],
    rows: list[dict[str, Any]],
) -> dict[str, Any]:
    """Per-case statistics over its runs (E_T std with ddof = 1; 0 for a single run); rows are
    the runs' run_row, in the order of records."""
    e_t = np.array([row["E_T"] for row in rows])
    compute_ms = 1e3 * np.concatenate([r.compute_s.ravel() for r in records])
    residual = np.concatenate([r.terminal_residual.ravel() for r in records])
    known = [d for d in dones if d is not None]
    return {
        "case": case,
        "description": CASES[case].description if case in CASES else "",
        "runs": len(rows),
        "E_T_mean": float(e_t.mean()),
        "E_T_std": float(e_t.std(ddof=1)) if len(e_t) > 1 else 0.0,
        "E_T_min": float(e_t.min()),
        "E_T_max": float(e_t.max()),
        "converged": sum(row["converged"] for row in rows),
        # Stricter: e(t) <= 0.05 everywhere once each phase has had SETTLE_S to form.
        "held": sum(
            all(v is not None and v <= THRESHOLD for v in row["settled_max"]) for row in rows
        ),
        "settled_max": [
            _nanmax(v) for v in zip(*(row["settled_max"] for row in rows), strict=True)
        ],
        "settled": sum(row["settled"] for row in rows),
        "settle_error_max": float(np.max([row["settle_error_max"] for row in rows])),
        "v_change_max": float(np.max([row["v_change_max"] for row in rows])),
        "omega_change_max": float(np.max([row["omega_change_max"] for row in rows])),
        "min_distance_m": float(np.min([row["min_distance_m"] for row in rows])),
        "nash_gap_mean": _nanmean([row["nash_gap_mean"] for row in rows]),
        "nash_gap_judged": _nanmean([row["nash_gap_judged"] for row in rows]),
        "plan_inconsistency": float(np.mean([row["plan_inconsistency"] for row in rows])),
        "window_mean": float(np.mean([row["window_mean"] for row in rows])),
        "window_max": float(np.max([row["window_max"] for row in rows])),
        "final_error_mean": float(np.mean([row["final_error"] for row in rows])),
        # Per formation phase: mean time from its start to the first e(t) <= 0.05, over the
        # runs that got there (reach_count of them).
        "reach_s_mean": [_nanmean(v) for v in zip(*(row["reach_s"] for row in rows), strict=True)],
        "reach_count": [
            sum(x is not None for x in v)
            for v in zip(*(row["reach_s"] for row in rows), strict=True)
        ],
        "compute_ms_mean": float(compute_ms.mean()),
        "compute_ms_p99": float(np.percentile(compute_ms, 99)),
        "repaired_fraction": float(np.mean([r.repaired.mean() for r in records])),
        "terminal_residual_median": float(np.median(residual)),
        "terminal_residual_max": float(residual.max()),
        "iterations_mean": float(np.mean([r.generations.mean() for r in records])),
        "wall_s_mean": float(np.mean([d.wall_s for d in known])) if known else None,
        "cpu_s_mean": float(np.mean([d.cpu_s for d in known])) if known else None,
    }


CSV_FIELDS = (
    "case",
    "runs",
    "E_T_mean",
    "E_T_std",
    "E_T_min",
    "E_T_max",
    "converged",
    "held",
    "settled",
    "settle_error_max",
    "v_change_max",
    "omega_change_max",
    "min_distance_m",
    "nash_gap_mean",
    "nash_gap_judged",
    "plan_inconsistency",
    "settled_max",
    "window_mean",
    "window_max",
    "final_error_mean",
    "reach_s_mean",
    "compute_ms_mean",
    "compute_ms_p99",
    "repaired_fraction",
    "terminal_residual_median",
    "terminal_residual_max",
    "iterations_mean",
    "wall_s_mean",
    "cpu_s_mean",
)


def write_summary(
    out: Path,
    records: dict[str, list[RunRecord]],
    dones: dict[str, list[RunTimes | None]],
    extra: dict[str, Any],
) -> dict[str, Any]:
    """summary.json (cases, runs, campaign facts) and summary.csv (one row per case)."""
    rows = {
        c: [run_row(c, r, d) for r, d in zip(records[c], dones[c], strict=True)] for c in records
    }
    cases = [case_summary(c, records[c], dones[c], rows[c]) for c in records]
    runs = [row for c in records for row in rows[c]]
    summary = {**extra, "cases": cases, "runs": runs}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    with (out / "summary.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for row in cases:
            # A list per formation phase: one cell, values joined by ";".
            lists = {
                key: ";".join(f"{v}" for v in row[key]) for key in ("reach_s_mean", "settled_max")
            }
            writer.writerow({**row, **lists})
    return summary


def write_figures(out: Path, records: dict[str, list[RunRecord]]) -> list[Path]:
    """The paper's Figs. 3-5 for whichever of their cases ran, and all cases' e(t) together."""
    from viz import figures  # matplotlib only when figures are drawn

    folder = out / "figures"
    folder.mkdir(exist_ok=True)
    first = next(iter(records.values()))[0].resolved_scenario()
    windows = scenario_windows(first)
    switches = [p.start_s for p in first.formation if 0 < p.start_s <= first.run.duration_s]

    def errors(case: str) -> tuple[np.ndarray, np.ndarray]:
        return records[case][0].t, np.stack([r.error for r in records[case]])

    label = {**LABELS, **{c: c for c in records if c not in LABELS}}
    written = []
    if all(c in records for c in REPAIR_CASES[:2]):
        shown = [c for c in REPAIR_CASES if c in records]
        path = folder / "fig3_trajectories.png"
        panels = [(f"{label[c]}, seed {_seed(records[c][0])}", records[c][0]) for c in shown]
        # The paper's point is that runs without repair sometimes go wrong: show the worst too.
        worst = max(records[shown[0]], key=lambda r: float(r.E_T))
        if worst is not records[shown[0]][0]:
            panels.insert(1, (f"{label[shown[0]]}, worst E_T (seed {_seed(worst)})", worst))
        figures.trajectory_figure(panels, path)
        written.append(path)
        path = folder / "fig4_error_repair.png"
        figures.error_band_figure(
            [(label[c], *errors(c)) for c in shown],
            path,
            windows=windows,
            switch_times_s=switches,
        )
        written.append(path)
    if all(c in records for c in SQP_PAIR):
        path = folder / "fig5_ccpso_vs_sqp.png"
        figures.error_comparison_figure(
            [(label[c], *errors(c)) for c in FIG5_CASES if c in records],
            path,
            title="CCPSO-MPC versus SQP-MPC",
            windows=windows,
            switch_times_s=switches,
            zooms_s=[(0.0, 15.0), *((s - 3.0, s + 7.0) for s in switches)],
        )
        written.append(path)
    path = folder / "cases_error.png"
    figures.error_comparison_figure(
        [(c, *errors(c)) for c in records],
        path,
        title="e(t) of every case" + ("" if len(records) <= 3 else ": mean over runs"),
        windows=windows,
        switch_times_s=switches,
        zooms_s=[(0.0, 15.0), *((s - 3.0, s + 7.0) for s in switches)],
        show_max=len(records) <= 3,
    )
    written.append(path)
    return written


def _nanmax(values: Sequence[float | None]) -> float | None:
    finite = [v for v in values if v is not None]
    return float(np.max(finite)) if finite else None


def _nanmean(values: Sequence[float | None]) -> float | None:
    finite = [v for v in values if v is not None]
    return float(np.mean(finite)) if finite else None


def _seed(record: RunRecord) -> int:
    return record.resolved_scenario().run.seed


def format_table(cases: list[dict[str, Any]]) -> str:
    """The summary as a fixed-width table for the terminal."""
    header = (
        f"{'case':<21} {'runs':>4} {'E_T mean':>9} {'std':>7} {'min':>7} {'max':>7} "
        f"{'conv':>5} {'held':>5} {'settled':>7} {'|dw| max':>8} {'|dv| max':>8} "
        f"{'win mean':>9} {'win max':>8} {'reach s':>11} {'ms/step':>8} {'p99 ms':>7}"
    )
    lines = [header]
    for c in cases:
        reach = "/".join("-" if v is None else f"{v:.1f}" for v in c["reach_s_mean"])
        lines.append(
            f"{c['case']:<21} {c['runs']:>4} {c['E_T_mean']:>9.4f} {c['E_T_std']:>7.4f} "
            f"{c['E_T_min']:>7.4f} {c['E_T_max']:>7.4f} {c['converged']:>2}/{c['runs']:<2} "
            f"{c['held']:>2}/{c['runs']:<2} {c['settled']:>4}/{c['runs']:<2} "
            f"{c['omega_change_max']:>8.4f} {c['v_change_max']:>8.4f} "
            f"{c['window_mean']:>9.4f} {c['window_max']:>8.4f} {reach:>11} "
            f"{c['compute_ms_mean']:>8.2f} {c['compute_ms_p99']:>7.2f}"
        )
    return "\n".join(lines)
