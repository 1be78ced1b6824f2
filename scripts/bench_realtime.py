"""Benchmark (measures, never asserts): realtime runs at 5 Hz with the default N-robot scenarios.

    python -m scripts.bench_realtime --duration 6 --counts 10 20 50
    python -m scripts.bench_realtime --lease 1.0      # how fast a frozen agent is noticed
    python -m scripts.bench_realtime --no-refine      # agents end each step at their report

For each robot count it launches `scripts.launch --mode realtime --robots N` and reads the
record: the deadline hit rate, the generations completed per robot-step (and the share of
robot-steps whose applied plan is a refinement sent after the first report), the inputs missing,
e(t) at the start and at the end, and how much of the machine's CPU time the hypervisor took
(steal: on a virtual machine it decides whether a count holds in a given minute). The largest
count that meets every deadline with the full L generations is searched upwards from 1. A run
that fails is reported with the launcher's last error line.

--lease: the paper's scenario in real time; agent 1 is SIGSTOPped at t = 3 s for twice the
lease, then resumed. Reports how long after the SIGSTOP the world named it gone (its
liveliness token expired), how many steps its robot went without input, and whether it
rejoined.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from scripts.cli import check_duration, find_child
from world.model.record import RunRecord
from world.runtime.cli import check_lease, fail
from world.runtime.codec import WireError
from world.runtime.cores import PIN_CHOICES
from world.runtime.host_cpu import step_shares_percent
from world.runtime.session import check_endpoint
from world.runtime.spawn import child_environment


def run(
    robots: int,
    duration_s: float,
    timeout_s: float,
    router: str | None,
    *,
    refine: bool = True,
    pin: str = "auto",
) -> dict[str, Any]:
    """One realtime run of the default `robots`-robot scenario; its figures, or why it failed."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.npz"
        argv = [sys.executable, "-m", "scripts.launch", "--mode", "realtime"]
        argv += ["--robots", str(robots), "--duration", f"{duration_s:g}", "--out", str(out)]
        if router is not None:
            argv += ["--router", router]
        if not refine:
            argv.append("--no-refine")
        argv += ["--pin", pin]
        env = child_environment()
        start = time.perf_counter()
        try:
            done = subprocess.run(
                argv, env=env, capture_output=True, text=True, timeout=timeout_s, check=False
            )
        except subprocess.TimeoutExpired:
            return {"robots": robots, "failed": f"no end after {timeout_s:g} s"}
        wall_s = time.perf_counter() - start
        errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
        if not out.exists():
            return {"robots": robots, "failed": errors[-1] if errors else "no record"}
        record = RunRecord.load(out)
    if not len(record.inputs):
        return {"robots": robots, "failed": errors[-1] if errors else "no step"}
    answered = ~record.input_missing
    gens = record.generations[answered]
    full = record.resolved_scenario().ccpso.generations
    return {
        "robots": robots,
        "exit_code": done.returncode,
        "deadline_hit_rate": round(float(record.deadline_met.mean()), 4),
        "inputs_missing_fraction": round(float(record.input_missing.mean()), 4),
        "generations_mean": round(float(gens.mean()), 1) if gens.size else 0.0,
        "generations_min": int(gens.min()) if gens.size else 0,
        "full_generations_fraction": round(float((gens >= full).mean()), 3) if gens.size else 0.0,
        "refined_fraction": round(float(record.refined.mean()), 3),
        "refinement_late_fraction": round(float(record.refinement_late.mean()), 4),
        "error_start": round(float(record.error[0]), 3),
        "error_end": round(float(record.error[-1]), 3),
        "tick_late_max_ms": round(1000 * float(record.tick_late_s.max(initial=0.0)), 1),
        "input_slack_min_ms": _min_ms(record.input_slack_s),
        **(step_shares_percent(record.cpu_stolen, record.cpu_idle) or {}),
        "launcher_wall_s": round(wall_s, 1),
    }


def _min_ms(values_s: np.ndarray) -> float | None:
    """The smallest finite value in ms (None when there is none)."""
    finite = values_s[np.isfinite(values_s)]
    return round(1000 * float(finite.min()), 1) if finite.size else None


def frozen_agent(lease_s: float, timeout_s: float) -> dict[str, Any]:
    """SIGSTOP agent 1 at t = 3 s for 2 x lease, then SIGCONT; detection latency and rejoin."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.npz"
        argv = [sys.executable, "-m", "scripts.launch", "--mode", "realtime", "--duration", "12"]
        argv += ["--lease", f"{lease_s:g}", "--out", str(out)]
        env = child_environment()
        proc = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
        assert proc.stderr is not None
        text, stopped_at, detected_at, resumed_at = "", None, None, 0.0
        deadline = time.perf_counter() + timeout_s
        while time.perf_counter() < deadline and (chunk := os.read(proc.stderr.fileno(), 4096)):
            text += chunk.decode(errors="replace")
            steps = [int(n) for n in re.findall(r"\] (\d+)/", text)]
            if stopped_at is None and steps and steps[-1] >= 15:
                victim = find_child(proc.pid, "--robot\x001\x00")
                if victim is None:
                    break
                os.kill(victim, signal.SIGSTOP)
                stopped_at = time.perf_counter()
            if stopped_at is not None and detected_at is None and "robot 1 left" in text:
                detected_at = time.perf_counter()
                time.sleep(max(0.0, stopped_at + 2 * lease_s - detected_at))
                os.kill(victim, signal.SIGCONT)
                resumed_at = time.perf_counter()
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        if stopped_at is None or detected_at is None or not out.exists():
            return {"lease_s": lease_s, "failed": "no detection" if stopped_at else "no run"}
        record = RunRecord.load(out)
    missing = record.input_missing[:, 1]
    after = np.flatnonzero(missing)
    return {
        "lease_s": lease_s,
        "detected_after_s": round(detected_at - stopped_at, 2),
        "frozen_s": round(resumed_at - stopped_at, 2),
        "steps_without_input": int(missing.sum()),
        "rejoined": bool(after.size) and int(after[-1]) < len(missing) - 1,
        "others_missing": int(np.delete(record.input_missing, 1, axis=1).sum()),
        "exit_code": proc.returncode,
    }


def meets_full_rate(result: dict[str, Any]) -> bool:
    return (
        "failed" not in result
        and result["deadline_hit_rate"] == 1.0
        and result["full_generations_fraction"] == 1.0
    )


def check_arguments(args: argparse.Namespace) -> None:
    """Bad values end here with one line and exit code 2, not in a launched run."""
    check_duration(args.duration)
    if any(robots < 1 for robots in args.counts):
        fail(f"--counts: every count must be >= 1, got {args.counts}")
    if args.search_max < 0:
        fail(f"--search-max: must be >= 0, got {args.search_max}")
    if not args.timeout > 0:
        fail(f"--timeout: must be > 0 seconds, got {args.timeout:g}")
    try:
        if args.lease is not None:
            check_lease(args.lease)
        if args.router is not None:
            check_endpoint(args.router)
    except WireError as exc:
        fail(str(exc).replace("endpoint:", "--router:", 1))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m scripts.bench_realtime", description=__doc__)
    parser.add_argument("--duration", type=float, default=6.0, help="simulated s per run")
    parser.add_argument("--counts", type=int, nargs="*", default=[10, 20, 50])
    parser.add_argument("--search-max", type=int, default=12, help="0: no search")
    parser.add_argument("--timeout", type=float, default=600.0, help="per run, seconds")
    parser.add_argument(
        "--router", metavar="ENDPOINT", help="run every process through a router at ENDPOINT"
    )
    parser.add_argument(
        "--lease", type=float, metavar="S", help="measure a frozen agent's detection instead"
    )
    parser.add_argument(
        "--no-refine", action="store_true", help="agents end each step at their report"
    )
    parser.add_argument(
        "--pin", choices=PIN_CHOICES, default="auto", help="the launcher's --pin (default: auto)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    check_arguments(args)
    if args.lease is not None:
        print(json.dumps(frozen_agent(args.lease, args.timeout)), flush=True)
        return 0

    def measure(robots: int) -> dict[str, Any]:
        refine = not args.no_refine
        return run(robots, args.duration, args.timeout, args.router, refine=refine, pin=args.pin)

    largest = 0
    for robots in range(1, args.search_max + 1):
        result = measure(robots)
        print(json.dumps(result), flush=True)
        if not meets_full_rate(result):
            break
        largest = robots
    if args.search_max:
        print(json.dumps({"largest_count_full_generations_every_deadline": largest}), flush=True)
    for robots in args.counts:
        result = measure(robots)
        print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
