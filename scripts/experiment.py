"""Monte Carlo campaigns of seeded in-process runs (Section IV): records, summary, figures."""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from scripts.cli import (
    ProgressBar,
    add_scenario_arguments,
    check_writable_folder,
    scenario_from_args,
)
from world.model.convergence import (
    THRESHOLD,
    judge_run,
    scenario_reach_times,
    scenario_settled_max,
    scenario_windows,
)
from world.model.record import RunRecord
from world.model.scenario import Scenario, ScenarioError
from world.model.scenario_file import scenario_from_dict, scenario_from_json
from world.runtime.cli import fail


@dataclass(frozen=True)
class Case:
    """A campaign case: what it is and the scenario keys it sets ("table.key": value)."""

    description: str
    settings: dict[str, Any]


_CCPSO = {"mpc.optimizer": "ccpso", "ccpso.repair": True}
CASES: dict[str, Case] = {
    "ccpso": Case("CCPSO-MPC with repair (scenario's CCPSO settings)", _CCPSO),
    "ccpso-norepair": Case(
        "CCPSO-MPC without repair", {"mpc.optimizer": "ccpso", "ccpso.repair": False}
    ),
    "sqp": Case("SQP-MPC (SLSQP, plans exchanged once per step)", {"mpc.optimizer": "sqp"}),
    "ccpso-warm": Case(
        "CCPSO, warm start from the shifted plan", {**_CCPSO, "ccpso.warm_start": True}
    ),
    "ccpso-cold": Case("CCPSO, random initialisation only", {**_CCPSO, "ccpso.warm_start": False}),
    "ccpso-reeval": Case(
        "CCPSO, stale bests re-evaluated", {**_CCPSO, "ccpso.reevaluate_bests": True}
    ),
    "ccpso-noreeval": Case("CCPSO, stale bests kept", {**_CCPSO, "ccpso.reevaluate_bests": False}),
    **{
        f"ccpso-clamp{clamp:g}": Case(
            f"CCPSO, velocity clamp {clamp:g} x box width",
            {**_CCPSO, "ccpso.velocity_clamp": clamp},
        )
        for clamp in (0.1, 0.2, 0.5, 1.0)
    },
}
DEFAULT_CASES = ("ccpso", "ccpso-norepair", "sqp")
# Figures: (without repair, with repair) for Figs. 3 and 4, (proposed, baseline) for Fig. 5.
REPAIR_PAIR = ("ccpso-norepair", "ccpso")
SQP_PAIR = ("ccpso", "sqp")


def case_scenario(base: Scenario, case: str, seed: int) -> Scenario:
    """The base scenario with a case's settings and run.seed = seed."""
    data = base.to_dict()
    for dotted, value in CASES[case].settings.items():
        table, key = dotted.split(".")
        data[table][key] = value
    data["run"]["seed"] = seed
    return scenario_from_dict(data)


@dataclass(frozen=True)
class Task:
    """One seeded run of a case, sent to a worker process."""

    case: str
    seed: int
    scenario_json: str
    record_path: str


@dataclass(frozen=True)
class TaskDone:
    """A finished run: where its record is, its wall time and its worker's CPU time (s).

    CPU time is what the run costs on a machine that others share; wall time is what it took.
    """

    case: str
    seed: int
    record_path: str
    wall_s: float
    cpu_s: float


def run_task(task: Task) -> TaskDone:
    """One seeded run in a worker process; its record is written to task.record_path."""
    from agents.inprocess import run_inprocess  # the worker imports the solvers, not the parent

    start, start_cpu = time.perf_counter(), time.process_time()
    record = run_inprocess(scenario_from_json(task.scenario_json))
    wall_s, cpu_s = time.perf_counter() - start, time.process_time() - start_cpu
    record.save(task.record_path)
    return TaskDone(task.case, task.seed, task.record_path, wall_s, cpu_s)


# ---------------------------------------------------------------------------------------------
# Summary: every number recomputable from the records (wall and CPU time aside: a record holds
# only the optimiser's compute_s)


def run_row(case: str, record: RunRecord, done: TaskDone | None) -> dict[str, Any]:
    scenario = record.resolved_scenario()
    judged = judge_run(scenario, record.error)
    return {
        "case": case,
        "seed": scenario.run.seed,
        "E_T": float(record.E_T),
        "converged": judged.converged,
        "window_mean": judged.mean,
        "window_max": judged.max,
        "final_error": float(record.error[-1]),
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


def case_summary(
    case: str,
    records: list[RunRecord],
    dones: list[TaskDone | None],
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
    dones: dict[str, list[TaskDone | None]],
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

    label = {
        "ccpso": "CCPSO-MPC with repair",
        "ccpso-norepair": "CCPSO-MPC without repair",
        "sqp": "SQP-MPC",
    }
    written = []
    if all(c in records for c in REPAIR_PAIR):
        path = folder / "fig3_trajectories.png"
        panels = [(f"{label[c]}, seed {_seed(records[c][0])}", records[c][0]) for c in REPAIR_PAIR]
        # The paper's point is that runs without repair sometimes go wrong: show the worst too.
        worst = max(records[REPAIR_PAIR[0]], key=lambda r: float(r.E_T))
        if worst is not records[REPAIR_PAIR[0]][0]:
            panels.insert(1, (f"{label[REPAIR_PAIR[0]]}, worst E_T (seed {_seed(worst)})", worst))
        figures.trajectory_figure(panels, path)
        written.append(path)
        path = folder / "fig4_error_repair.png"
        figures.error_band_figure(
            [(label[c], *errors(c)) for c in REPAIR_PAIR],
            path,
            windows=windows,
            switch_times_s=switches,
        )
        written.append(path)
    if all(c in records for c in SQP_PAIR):
        path = folder / "fig5_ccpso_vs_sqp.png"
        figures.error_comparison_figure(
            [(label[c], *errors(c)) for c in SQP_PAIR],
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


# ---------------------------------------------------------------------------------------------
# Command line


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m scripts.experiment",
        description="Run a Monte Carlo campaign of seeded in-process runs per case, in parallel "
        "worker processes, and write per-run records, summary.json/.csv and figures.",
    )
    add_scenario_arguments(parser)
    parser.add_argument(
        "--cases",
        default=",".join(DEFAULT_CASES),
        help=f"comma-separated cases (default {','.join(DEFAULT_CASES)}; known: "
        f"{', '.join(CASES)})",
    )
    parser.add_argument(
        "--runs", default="30", help="seeded runs per case, seeds seed..seed+runs-1 (default 30)"
    )
    parser.add_argument(
        "--workers",
        default=str(os.cpu_count() or 1),
        help="worker processes (default: one per core)",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("results"), help="output folder (default results/)"
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    return parser


def _positive_int(text: str, option: str) -> int:
    try:
        value = int(text)
    except ValueError:
        fail(f"{option}: must be a whole number >= 1, got {text!r}")
    if value < 1:
        fail(f"{option}: must be a whole number >= 1, got {text!r}")
    return value


def _cases(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    if not names:
        fail(f"--cases: give at least one case (known: {', '.join(CASES)})")
    for name in names:
        if name not in CASES:
            fail(f"--cases: unknown case {name!r} (known: {', '.join(CASES)})")
    return list(dict.fromkeys(names))


def _writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(f"--out: cannot write to {str(out)!r}: {exc.strerror or exc}")
    check_writable_folder(out, "--out")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.optimizer is not None or args.no_repair:
        fail("--optimizer, --no-repair: the cases set these; choose with --cases")
    cases = _cases(args.cases)
    runs = _positive_int(args.runs, "--runs")
    workers = _positive_int(args.workers, "--workers")
    base = scenario_from_args(args)
    _writable(args.out)
    tasks = []
    try:
        for seed in range(base.run.seed, base.run.seed + runs):
            for case in cases:
                folder = args.out / "records" / case
                folder.mkdir(parents=True, exist_ok=True)
                tasks.append(
                    Task(
                        case,
                        seed,
                        case_scenario(base, case, seed).to_json(),
                        str(folder / f"seed-{seed:04d}.npz"),
                    )
                )
    except ScenarioError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"--out: cannot write to {str(args.out)!r}: {exc.strerror or exc}")
    # The cheap SQP runs go last so they fill the gaps the long ones leave at the end.
    tasks.sort(key=lambda task: CASES[task.case].settings.get("mpc.optimizer") == "sqp")

    start = time.perf_counter()
    try:
        done = run_tasks(tasks, workers)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except RunFailedError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    wall_s = time.perf_counter() - start

    records: dict[str, list[RunRecord]] = {case: [] for case in cases}
    dones: dict[str, list[TaskDone | None]] = {case: [] for case in cases}
    for item in sorted(done, key=lambda d: (cases.index(d.case), d.seed)):
        records[item.case].append(RunRecord.load(item.record_path))
        dones[item.case].append(item)
    summary = write_summary(
        args.out,
        records,
        dones,
        {
            "command": " ".join(["python -m scripts.experiment", *(argv or sys.argv[1:])]),
            "campaign_wall_s": wall_s,
            "campaign_cpu_s": sum(item.cpu_s for item in done),
            "workers": workers,
            "git_commit": _git_commit(),
            "criterion": "e(t) <= 0.05 throughout every judged window (world.convergence)",
            "windows_s": scenario_windows(base).tolist(),
        },
    )
    figures = [] if args.no_figures else write_figures(args.out, records)
    print(format_table(summary["cases"]))
    cpu_s = sum(item.cpu_s for item in done)
    print(
        f"campaign      {len(tasks)} runs in {wall_s:.1f} s on {workers} workers "
        f"({cpu_s:.0f} CPU-s in the runs)"
    )
    print(f"summary       {args.out / 'summary.json'}, {args.out / 'summary.csv'}")
    for path in figures:
        print(f"figure        {path}")
    return 0


def _git_commit() -> str | None:
    """The commit the code ran from (with "+dirty" for local changes), if this is a checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if head.returncode != 0:
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


class RunFailedError(RuntimeError):
    """A run raised in its worker; the message names the case and the seed."""


def run_tasks(tasks: list[Task], workers: int) -> list[TaskDone]:
    """Run the tasks in spawned worker processes, with a progress bar on stderr."""
    # Parallelism is across processes: a BLAS thread pool per worker only fights for the cores.
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")
    progress = ProgressBar(len(tasks), "runs")
    progress.update(0)
    done: list[TaskDone] = []
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
    try:
        submitted: dict[Future[TaskDone], Task] = {pool.submit(run_task, t): t for t in tasks}
        pending = set(submitted)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                task = submitted[future]
                try:
                    item = future.result()
                except Exception as exc:
                    raise RunFailedError(
                        f"run {task.case} seed {task.seed} failed: {exc!r}"
                    ) from exc
                done.append(item)
                progress.update(len(done), f"last: {item.case} seed {item.seed}")
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        progress.close()
        raise
    pool.shutdown()
    progress.close()
    return done


def format_table(cases: list[dict[str, Any]]) -> str:
    """The summary as a fixed-width table for the terminal."""
    header = (
        f"{'case':<16} {'runs':>4} {'E_T mean':>9} {'std':>7} {'min':>7} {'max':>7} "
        f"{'conv':>5} {'held':>5} {'win mean':>9} {'win max':>8} {'reach s':>11} {'ms/step':>8} "
        f"{'p99 ms':>7}"
    )
    lines = [header]
    for c in cases:
        reach = "/".join("-" if v is None else f"{v:.1f}" for v in c["reach_s_mean"])
        lines.append(
            f"{c['case']:<16} {c['runs']:>4} {c['E_T_mean']:>9.4f} {c['E_T_std']:>7.4f} "
            f"{c['E_T_min']:>7.4f} {c['E_T_max']:>7.4f} {c['converged']:>2}/{c['runs']:<2} "
            f"{c['held']:>2}/{c['runs']:<2} "
            f"{c['window_mean']:>9.4f} {c['window_max']:>8.4f} {reach:>11} "
            f"{c['compute_ms_mean']:>8.2f} {c['compute_ms_p99']:>7.2f}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
