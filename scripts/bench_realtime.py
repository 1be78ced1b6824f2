"""Benchmark (measures, never asserts): realtime runs at 5 Hz with the default N-robot scenarios.

For each robot count it launches `scripts.launch --mode realtime --robots N` and reads the
record: the deadline hit rate and the generations completed per robot-step. The largest count
that meets every deadline with the full L generations is searched upwards from 1.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from world.record import RunRecord

ROOT = Path(__file__).resolve().parents[1]


def run(robots: int, duration_s: float, timeout_s: float) -> dict[str, float] | None:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.npz"
        argv = [sys.executable, "-m", "scripts.launch", "--mode", "realtime"]
        argv += ["--robots", str(robots), "--duration", f"{duration_s:g}", "--out", str(out)]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        try:
            subprocess.run(argv, env=env, capture_output=True, timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired:
            return None
        if not out.exists():
            return None
        record = RunRecord.load(out)
    gens = record.generations
    full = record.resolved_scenario().ccpso.generations
    return {
        "robots": robots,
        "deadline_hit_rate": float(record.deadline_met.mean()),
        "generations_mean": float(gens.mean()),
        "generations_min": int(gens.min()),
        "full_generations_fraction": float((gens >= full).mean()),
        "final_error": float(record.error[-1]),
        "tick_late_max_s": float(record.tick_late_s.max(initial=0.0)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scripts.bench_realtime", description=__doc__)
    parser.add_argument("--duration", type=float, default=6.0, help="simulated s per run")
    parser.add_argument("--counts", type=int, nargs="*", default=[10, 20, 50])
    parser.add_argument("--search-max", type=int, default=12)
    parser.add_argument("--timeout", type=float, default=400.0)
    args = parser.parse_args(argv)
    largest = 0
    for robots in range(1, args.search_max + 1):
        result = run(robots, args.duration, args.timeout)
        print(json.dumps(result), flush=True)
        if result is None or result["deadline_hit_rate"] < 1 or result["generations_min"] < 100:
            break
        largest = robots
    print(json.dumps({"largest_full_100_generations_at_5_hz": largest}), flush=True)
    for robots in args.counts:
        print(json.dumps(run(robots, args.duration, args.timeout)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
