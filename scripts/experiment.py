"""Monte Carlo campaigns of seeded in-process runs (Section IV): records, summary, figures."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

from scripts.campaign_cases import CASES, DEFAULT_CASES, case_scenario, seeded
from scripts.campaign_summary import format_table, write_figures, write_summary
from scripts.cli import (
    ProgressBar,
    add_scenario_arguments,
    check_optimizer_installed,
    scenario_from_args,
)
from world.model.convergence import (
    scenario_windows,
)
from world.model.record import RunRecord
from world.model.scenario import Scenario, ScenarioError
from world.model.scenario_file import scenario_from_json
from world.runtime.cli import check_writable_folder, fail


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
    if args.optimizer is not None or args.no_repair or args.no_polish:
        fail("--optimizer, --no-repair, --no-polish: the cases set these; choose with --cases")
    cases = _cases(args.cases)
    runs = _positive_int(args.runs, "--runs")
    workers = _positive_int(args.workers, "--workers")
    base = scenario_from_args(args)
    for case in cases:
        check_optimizer_installed(CASES[case].settings.get("mpc.optimizer", "ccpso"))
    _writable(args.out)
    tasks = _tasks(base, cases, runs, args.out)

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


def _tasks(base: Scenario, cases: list[str], runs: int, out: Path) -> list[Task]:
    """One task per seed and case, each with its record's path (the folders made here); a case
    whose runs do not depend on the seed (SQP, the references) runs once, on the first seed."""
    tasks = []
    try:
        for seed in range(base.run.seed, base.run.seed + runs):
            for case in cases:
                scenario = case_scenario(base, case, seed)
                if seed > base.run.seed and not seeded(scenario):
                    continue
                folder = out / "records" / case
                folder.mkdir(parents=True, exist_ok=True)
                path = str(folder / f"seed-{seed:04d}.npz")
                tasks.append(Task(case, seed, scenario.to_json(), path))
    except ScenarioError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"--out: cannot write to {str(out)!r}: {exc.strerror or exc}")
    # The one-off runs go last so they fill the gaps the long ones leave at the end.
    tasks.sort(key=lambda task: CASES[task.case].settings.get("mpc.optimizer", "ccpso") != "ccpso")
    return tasks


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


if __name__ == "__main__":
    raise SystemExit(main())
