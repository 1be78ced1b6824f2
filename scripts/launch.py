"""Run a formation scenario: all robots in one process (--transport inproc) for now."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from agents.ccpso import StepResult
from agents.inprocess import run_inprocess
from scripts.cli import ProgressBar, add_scenario_arguments, fail, scenario_from_args
from world.record import RunRecord
from world.scenario import Scenario


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m scripts.launch",
        description="Run the CCPSO-MPC formation controller on a scenario and write its record.",
    )
    add_scenario_arguments(parser)
    parser.add_argument(
        "--transport", choices=("inproc",), default="inproc", help="where the robots run"
    )
    parser.add_argument("--out", type=Path, default=Path("run.npz"), help="run record (.npz)")
    return parser


def summary(scenario: Scenario, record: RunRecord, wall_s: float) -> str:
    """The one-screen summary printed at the end of a run."""
    sim_s = scenario.step_count * scenario.run.dt_s
    lines = [
        f"robots        {scenario.robot_count} ({scenario.mpc.optimizer}, "
        f"repair {'on' if scenario.ccpso.repair else 'off'}, seed {scenario.run.seed})",
        f"simulated     {sim_s:.1f} s in {scenario.step_count} steps of {scenario.run.dt_s} s",
        f"E_T           {float(record.E_T):.4f}",
        f"e(0)          {record.error[0]:.4f}",
        f"e(t_f)        {record.error[-1]:.4f}",
        f"max e(t), last 5 s  {record.error[-round(5 / scenario.run.dt_s) - 1 :].max():.4f}",
        f"plans repaired      {100 * record.repaired.mean():.1f} %",
        f"wall time     {wall_s:.2f} s (real-time factor {sim_s / wall_s:.2f}x)",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    scenario = scenario_from_args(args)
    if args.out.parent and not args.out.parent.exists():
        fail(f"--out: folder {str(args.out.parent)!r} does not exist")
    progress = ProgressBar(scenario.step_count, "steps")

    def on_step(k: int, states: np.ndarray, result: StepResult) -> None:
        progress.update(k + 1)

    start = time.perf_counter()
    try:
        record = run_inprocess(scenario, on_step=on_step)
    except KeyboardInterrupt:
        progress.close()
        print("interrupted", file=sys.stderr)
        return 130
    wall_s = time.perf_counter() - start
    progress.close()
    record.save(args.out)
    print(summary(scenario, record, wall_s))
    print(f"record        {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
