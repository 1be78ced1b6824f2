"""The CCPSO generation of this tree against another checkout's, alternating, in one invocation.

Each measurement is a fresh interpreter in one tree (its own compiled kernels and caches), and
the two trees take turns, so a drift of the host's speed falls on both alike:

    python -m scripts.bench_kernel --against ../old-checkout --pairs 4

Per tree and turn it reports one robot's generation (50 particles, N = 10, repair on) with its
neighbours' plans held fixed: `scripts.bench`'s figure (wall, mean over 20 steps) and the
median over the steps of the thread's CPU time per generation (best of three passes, which a
busy host disturbs less); the CPU figure with the neighbours' plans changing every generation
(two sets in turn: nothing can be kept from one generation to the next); and the in-process
scenario of `--duration` s (five robots in one batch, the real exchange) per
robot-generation. It measures only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from world.runtime.cli import fail

# Runs in the tree under test (only what both trees have: scripts.bench, solve_step), as a
# worker: one line in ("fixed", "changing" or "inprocess"), one JSON line out.
_WORKER = r"""
import json, os, sys, time
try:
    import numpy as np
    from agents.inprocess import run_inprocess
    from agents.mpc.problem import step_problem
    from agents.mpc.solver import robot_rng, solve_step
    from world.model.scenario_file import default_scenario, with_overrides
except ImportError as exc:
    print(f"cannot import what it measures: {exc}", flush=True)
    raise SystemExit(1)
origin = os.path.abspath(sys.modules[run_inprocess.__module__].__file__)
if not origin.startswith(os.path.abspath(".") + os.sep):  # the tree lacks it: another's came
    print(f"its modules come from {os.path.dirname(origin)}", flush=True)
    raise SystemExit(1)

duration_s = float(sys.argv[1])
scenario = default_scenario()
steps = 20
record = run_inprocess(with_overrides(scenario, duration_s=steps * scenario.run.dt_s))
index, weight = scenario.neighbor_table()


def one_pass(changing):
    # per step: wall and this thread's CPU time per generation (preemption is not CPU time)
    rng = robot_rng(scenario.run.seed, 0)
    wall, cpu = [], []
    for k in range(1, steps):
        problem = step_problem(scenario, k, record.states[k], (0,))
        sets = [
            np.where(weight[0, :, None, None] > 0, record.plans[j][index[0]], 0.0)[None]
            for j in ((k, k - 1) if changing else (k,))
        ]

        def exchange(number, plans, sets=sets):
            return sets[number % len(sets)]

        start, start_cpu = time.perf_counter(), time.thread_time()
        result = solve_step(scenario, problem, record.plans[k - 1][0:1], [rng], exchange)
        generations = int(result.generations[0])
        cpu.append((time.thread_time() - start_cpu) / generations * 1e6)
        wall.append((time.perf_counter() - start) / generations * 1e6)
    return {"wall_us": float(np.mean(wall)), "cpu_us": float(np.median(cpu))}


one_pass(True)
print("ready", flush=True)
for line in sys.stdin:
    what = line.strip()
    if what == "inprocess":
        start = time.perf_counter()
        run = run_inprocess(with_overrides(scenario, duration_s=duration_s))
        wall_s = time.perf_counter() - start
        out = {
            "wall_s": wall_s,
            "us_per_robot_generation": wall_s / float(run.generations.sum()) * 1e6,
            "E_T": float(run.E_T),
        }
    else:
        out = one_pass(what == "changing")
    print(json.dumps(out), flush=True)
"""

FIGURES = {  # request -> the figures it gives
    "fixed": ("wall_us", "cpu_us"),
    "changing": ("wall_us", "cpu_us"),
    "inprocess": ("wall_s", "us_per_robot_generation"),
}


class Worker:
    """A long-lived interpreter whose imports come from `tree`, measuring on request."""

    def __init__(self, tree: Path, duration_s: float) -> None:
        env = {**os.environ, "PYTHONPATH": str(tree)}
        self.process = subprocess.Popen(
            [sys.executable, "-c", _WORKER, str(duration_s)],
            cwd=tree,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        if (line := self._line()) != "ready":
            raise RuntimeError(f"the worker in {tree} did not start: {line}")

    def _line(self) -> str:
        assert self.process.stdout is not None
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError("a worker exited")
        return line.strip()

    def measure(self, what: str) -> dict[str, float]:
        assert self.process.stdin is not None
        self.process.stdin.write(what + "\n")
        self.process.stdin.flush()
        return json.loads(self._line())

    def close(self) -> None:
        if self.process.stdin is not None:
            self.process.stdin.close()
        self.process.wait(timeout=30)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m scripts.bench_kernel", description=__doc__)
    parser.add_argument(
        "--against", type=Path, required=True, help="the other checkout (its root folder)"
    )
    parser.add_argument(
        "--pairs", type=int, default=20, help="turns of each tree, one robot (default 20)"
    )
    parser.add_argument(
        "--inprocess-pairs", type=int, default=3, help="turns of each tree, in-process (3)"
    )
    parser.add_argument(
        "--duration", type=float, default=20.0, help="in-process scenario, simulated s (20)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def check_args(args: argparse.Namespace) -> None:
    """Exit 2 naming the flag unless the other tree is a checkout and the counts make a run."""
    if not (args.against / "agents" / "mpc" / "ccpso.py").is_file():
        fail(f"--against: {str(args.against)!r} is not a ccmpc checkout (no agents/mpc/ccpso.py)")
    if args.pairs < 1 or args.inprocess_pairs < 1:
        fail(
            f"--pairs and --inprocess-pairs: must be >= 1, got {args.pairs}, {args.inprocess_pairs}"
        )
    if not 0 < args.duration <= 1000:
        fail(f"--duration: must be in (0, 1000] simulated seconds, got {args.duration}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    check_args(args)
    here = Path(__file__).resolve().parents[1]
    trees = {"this": here, "against": args.against.resolve()}
    workers = {"this": Worker(here, args.duration)}
    try:
        workers["against"] = Worker(trees["against"], args.duration)
    except RuntimeError as exc:  # an old checkout without what the worker measures
        workers["this"].close()
        fail(f"--against: {exc}")
    runs: dict[str, dict[str, list[dict[str, float]]]] = {
        name: {what: [] for what in FIGURES} for name in trees
    }
    try:
        for what in FIGURES:
            pairs = args.inprocess_pairs if what == "inprocess" else args.pairs
            for turn in range(pairs):
                order = ("against", "this") if turn % 2 == 0 else ("this", "against")
                for name in order:
                    runs[name][what].append(workers[name].measure(what))
    finally:
        for worker in workers.values():
            worker.close()
    summary: dict[str, object] = {"against": str(trees["against"])}
    for what, keys in FIGURES.items():
        for key in keys:
            this = [r[key] for r in runs["this"][what]]
            other = [r[key] for r in runs["against"][what]]
            ratios = [a / b for a, b in zip(this, other, strict=True)]
            summary[f"{what}_{key}"] = {
                "this_median": statistics.median(this),
                "against_median": statistics.median(other),
                "ratio_median": statistics.median(ratios),
                "pairs": len(ratios),
            }
    same = {r["E_T"] for name in trees for r in runs[name]["inprocess"]}
    summary["inprocess_E_T_identical"] = len(same) == 1
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for name, value in summary.items():
            if isinstance(value, dict):
                print(
                    f"{name}: this {value['this_median']:.2f}, against "
                    f"{value['against_median']:.2f} (medians); ratio {value['ratio_median']:.3f} "
                    f"(median of {value['pairs']} pairs)"
                )
        print(f"in-process E_T identical in every run: {summary['inprocess_E_T_identical']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
