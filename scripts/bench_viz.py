"""What Rerun logging costs a run: wall time of the in-process loop, and the logger's memory.

    python -m scripts.bench_viz wall --duration 20 --repeats 3
    python -m scripts.bench_viz memory --steps 10000

wall: the paper scenario in-process, interleaved: without Rerun; with an .rrd file; with a file
and a viewer (a windowless `rerun --serve-grpc`); with a file and that viewer SIGKILLed after a
third of the steps. Prints each run's loop wall time and the medians; records are compared
with the plain run's (compute_s aside) and must be identical.
memory: feeds the logger child steps of the paper run (file + a viewer that stops reading)
and samples the child's resident memory.
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import rerun_cli

from agents.inprocess import run_inprocess
from scripts.cli import check_duration
from scripts.compare_records import differing_fields
from scripts.network import free_port
from viz.live import LoggerProcess
from viz.options import VizOptions
from viz.sinks import windowless_viewer
from world.model.record import RunRecord
from world.model.scenario_file import default_scenario, with_overrides
from world.model.steps import StepTelemetry
from world.runtime.cli import fail

RERUN = Path(rerun_cli.__file__).with_name("rerun")
VIEWER_START_S = 30.0


def same_record(a: RunRecord, b: RunRecord) -> bool:
    """Every field but the machine's equal, bit for bit (NaN included)."""
    arrays = [{f.name: np.asarray(getattr(r, f.name)) for f in fields(RunRecord)} for r in (a, b)]
    return not differing_fields(*arrays)


def wall(duration_s: float, repeats: int) -> None:
    scenario = with_overrides(default_scenario(), duration_s=duration_s)
    run_inprocess(with_overrides(scenario, duration_s=0.4))  # compile the kernels first
    tmp = Path(tempfile.mkdtemp(prefix="ccmpc-bench-"))
    kill_at = scenario.step_count // 3
    reference: RunRecord | None = None
    times: dict[str, list[float]] = {}
    cpus: dict[str, list[tuple[float, float]]] = {}

    def timed(name: str, options: VizOptions | None, kill: Callable[[], None] | None) -> None:
        nonlocal reference
        children = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = time.process_time()
        start = time.perf_counter()
        if options is None:
            record = run_inprocess(scenario)
            loop_s = close_s = time.perf_counter() - start
            loop_cpu_s = time.process_time() - cpu
        else:
            with LoggerProcess(scenario, options) as viz:

                def on_step(telemetry: StepTelemetry) -> None:
                    viz.submit(telemetry)
                    if kill is not None and telemetry.k == kill_at:
                        kill()

                record = run_inprocess(scenario, on_step=on_step)
                loop_s = time.perf_counter() - start
                loop_cpu_s = time.process_time() - cpu
            close_s = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        logger_cpu_s = (after.ru_utime - children.ru_utime) + (after.ru_stime - children.ru_stime)
        reference = reference or record
        times.setdefault(name, []).append(loop_s)
        cpus.setdefault(name, []).append((loop_cpu_s, logger_cpu_s))
        print(
            f"{name:22s} loop {loop_s:6.2f} s wall, {loop_cpu_s:6.2f} s CPU; logger child "
            f"{logger_cpu_s:5.2f} s CPU; closed after {close_s:6.2f} s; "
            f"record identical: {same_record(record, reference)}",
            flush=True,
        )

    for i in range(repeats):
        timed("no rerun", None, None)
        timed("file", VizOptions(save=tmp / f"f{i}.rrd"), None)
        with windowless_viewer(free_port(), VIEWER_START_S) as (_, url):
            timed("file + viewer", VizOptions(save=tmp / f"v{i}.rrd", connect_viewer=url), None)
        with windowless_viewer(free_port(), VIEWER_START_S) as (viewer, url):
            options = VizOptions(save=tmp / f"k{i}.rrd", connect_viewer=url)
            timed("file + killed viewer", options, lambda v=viewer: os.killpg(v.pid, 9))
    base = statistics.median(times["no rerun"])
    print(f"\n{scenario.step_count} steps, load average {os.getloadavg()[0]:.1f}")
    base_cpu = statistics.median(c for c, _ in cpus["no rerun"])
    for name, values in times.items():
        median = statistics.median(values)
        loop_cpu = statistics.median(c for c, _ in cpus[name])
        child_cpu = statistics.median(c for _, c in cpus[name])
        print(
            f"{name:22s} median wall {median:6.2f} s ({100 * (median / base - 1):+.1f} %), "
            f"loop CPU {loop_cpu:6.2f} s ({100 * (loop_cpu / base_cpu - 1):+.1f} %), "
            f"logger CPU {child_cpu:5.2f} s ({100 * child_cpu / base_cpu:.1f} % of the loop's)"
        )


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def memory(steps: int, rate_hz: float, stop_at: int) -> None:
    """A viewer that accepts the connection and then stops reading (SIGSTOP at step stop_at):
    the worst case, since a viewer that is not there at all fails the sink at once."""
    base = run_inprocess(with_overrides(default_scenario(), duration_s=10.0))
    scenario = with_overrides(default_scenario(), duration_s=steps * 0.2)
    tmp = Path(tempfile.mkdtemp(prefix="ccmpc-bench-"))
    samples: list[float] = []
    start = time.perf_counter()
    with windowless_viewer(free_port(), VIEWER_START_S) as (viewer, url):
        options = VizOptions(save=tmp / "long.rrd", connect_viewer=url)
        with LoggerProcess(scenario, options) as viz:
            for k in range(steps):
                if k == stop_at:
                    os.killpg(viewer.pid, signal.SIGSTOP)
                step = base.telemetry(k % len(base.inputs))
                viz.submit(replace(step, k=k, t_s=k * 0.2))
                if k % 200 == 0:
                    samples.append(rss_mb(viz.process.pid))
                time.sleep(max(0.0, start + (k + 1) / rate_hz - time.perf_counter()))
            samples.append(rss_mb(viz.process.pid))
        os.killpg(viewer.pid, signal.SIGCONT)
    size_mb = (tmp / "long.rrd").stat().st_size / 1e6
    quarter = len(samples) // 4
    print(
        f"{steps} steps at {rate_hz:g}/s to a file and a viewer stopped at step {stop_at}: logger "
        f"RSS {samples[1]:.0f} MB after 200 steps, {samples[quarter]:.0f} MB after a quarter, "
        f"{max(samples):.0f} MB peak, {samples[-1]:.0f} MB at the end; .rrd {size_mb:.1f} MB; "
        f"{viz.dropped} steps dropped by the pipe; logger exit {viz.process.returncode}"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m scripts.bench_viz", description=__doc__)
    sub = parser.add_subparsers(dest="what", required=True)
    w = sub.add_parser("wall")
    w.add_argument("--duration", type=float, default=20.0)
    w.add_argument("--repeats", type=int, default=3)
    m = sub.add_parser("memory")
    m.add_argument("--steps", type=int, default=10_000)
    m.add_argument("--rate", type=float, default=200.0, help="steps per second fed")
    m.add_argument("--stop-viewer-at", type=int, default=1500, help="SIGSTOP the viewer here")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.what == "wall":
        check_duration(args.duration)
        if args.repeats < 1:
            fail(f"--repeats: must be >= 1, got {args.repeats}")
    else:
        if args.steps < 1:
            fail(f"--steps: must be >= 1, got {args.steps}")
        if not args.rate > 0:
            fail(f"--rate: must be > 0 steps per second, got {args.rate}")
        check_duration(args.steps * 0.2, "--steps")
    if args.what == "wall":
        wall(args.duration, args.repeats)
    else:
        memory(args.steps, args.rate, args.stop_viewer_at)
    return 0


if __name__ == "__main__":
    sys.exit(main())
