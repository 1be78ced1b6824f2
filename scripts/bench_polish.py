"""The polish against SLSQP on the same step problems: time per solve and the costs reached.

    python -m scripts.bench_polish [--problems 60] [--iterations 100] [--json]

Random one-robot problems of the paper's scenario (states near the start, random neighbour
plans, steps before, across and after the switch), each solved from the same random plan in the
box by the compiled Gauss-Newton SQP (agents/mpc/polish.py) and by SciPy's SLSQP with analytic
gradients (agents/mpc/sqp.py), alternating; both must meet e_jy(t_k + T) = 0.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from agents.mpc.polish import polish_plan
from agents.mpc.problem import neighbourhood, plan_costs, step_problem, terminal_lateral_error
from agents.mpc.sqp import robot_arrays, robot_neighbourhood, robot_problem, solve_robot
from world.model.scenario_file import default_scenario
from world.runtime.cli import fail


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m scripts.bench_polish", description=__doc__)
    parser.add_argument("--problems", type=int, default=60, help="problems timed (default 60)")
    parser.add_argument("--iterations", type=int, default=100, help="at most (default 100)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 1 <= args.problems <= 100_000 or not 1 <= args.iterations <= 1000:
        fail("--problems: 1 to 100000, --iterations: 1 to 1000")
    scenario = default_scenario()
    rng = np.random.default_rng(args.seed)
    box = ([0.0, -math.pi / 2], [0.5, math.pi / 2])
    rows = []
    while len(rows) <= args.problems:  # one more: the first compiles
        states = np.asarray(scenario.initial) + rng.normal(0.0, 0.4, (5, 3))
        problem = step_problem(scenario, int(rng.integers(0, 500)), states, tuple(range(5)))
        nbh = neighbourhood(problem, rng.uniform(*box, (5, 2, 10, 2)))
        for b in range(5):
            one, one_nbh = robot_problem(problem, b), robot_neighbourhood(nbh, b)
            start = rng.uniform(*box, (10, 2))
            lower, upper = one.bounds
            began = time.perf_counter()
            reference = solve_robot(one, one_nbh, start, args.iterations).plan
            slsqp_s = time.perf_counter() - began
            plan = start.copy()
            began = time.perf_counter()
            polish_plan(plan, *robot_arrays(one, one_nbh), lower, upper, args.iterations)
            polish_s = time.perf_counter() - began
            both = np.stack([plan, reference])[None]
            cost = plan_costs(one, one_nbh, both)[0]
            lateral = np.abs(terminal_lateral_error(one, one_nbh, both)[0])
            rows.append((polish_s, slsqp_s, cost[0], cost[1], lateral[0], lateral[1]))
    rows = np.array(rows[1 : args.problems + 1])
    polish_s, slsqp_s, ours, theirs, our_lat, their_lat = rows.T
    out = {
        "problems": len(rows),
        "polish_ms_median": 1e3 * float(np.median(polish_s)),
        "slsqp_ms_median": 1e3 * float(np.median(slsqp_s)),
        "time_ratio_median": float(np.median(slsqp_s / polish_s)),
        "polish_not_worse_share": float(np.mean(ours <= theirs * (1 + 1e-4) + 1e-9)),
        "cost_ratio_max": float(np.max(ours / theirs)),
        "polish_feasible_share": float(np.mean(our_lat < 1e-6)),
        "slsqp_feasible_share": float(np.mean(their_lat < 1e-6)),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"problems      {out['problems']} (the first, which compiles, left out)")
        print(
            f"per solve     polish {out['polish_ms_median']:.2f} ms, SLSQP "
            f"{out['slsqp_ms_median']:.2f} ms (median; SLSQP / polish "
            f"{out['time_ratio_median']:.1f}x)"
        )
        print(
            "cost          polish no worse than SLSQP in "
            f"{100 * out['polish_not_worse_share']:.0f} %, at worst {out['cost_ratio_max']:.3f}x"
        )
        print(
            f"e_jy = 0      polish {100 * out['polish_feasible_share']:.0f} %, SLSQP "
            f"{100 * out['slsqp_feasible_share']:.0f} % of the problems"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
