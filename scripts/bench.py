"""Benchmarks: CCPSO generation cost, the paper's scenario in one process; they measure only.

--realtime runs scripts.bench_realtime instead: the largest robot count that meets every
deadline at 5 Hz with the full generations, and the generations reached at 10, 20, 50 robots.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from agents.inprocess import run_inprocess
from agents.mpc.problem import step_problem
from agents.mpc.solver import robot_rng, solve_step
from world.model.scenario import Scenario
from world.model.scenario_file import default_scenario, with_overrides
from world.runtime.host_cpu import describe_shares, interval_shares_percent, read_cpu_times
from world.runtime.wire import BestWire, Limits, decode_best, encode_best


def generation_us_single_robot(scenario: Scenario, steps: int = 20) -> float:
    """Mean wall time of one generation of one robot's swarm (B = 1), microseconds.

    The robot solves real problems: the states of an in-process run of the scenario, with its
    neighbours' plans of that run held fixed (no transport in the measurement).
    """
    warmup = with_overrides(scenario, duration_s=steps * scenario.run.dt_s)
    record = run_inprocess(warmup)
    index, weight = scenario.neighbor_table()
    robot = 0
    rng = robot_rng(scenario.run.seed, robot)
    total_s = 0.0
    generations = 0
    for k in range(steps):
        problem = step_problem(scenario, k, record.states[k], (robot,))
        neighbours = np.where(weight[robot, :, None, None] > 0, record.plans[k][index[robot]], 0.0)

        def exchange(number: int, plans: np.ndarray, nbr: np.ndarray = neighbours) -> np.ndarray:
            return nbr[None]

        previous = record.plans[k - 1][robot : robot + 1] if k else np.zeros((1, 10, 2))
        start = time.perf_counter()
        result = solve_step(scenario, problem, previous, [rng], exchange)
        total_s += time.perf_counter() - start
        generations += int(result.generations[0])
    return total_s / generations * 1e6


def best_message_us(scenario: Scenario, repeats: int = 20000) -> dict[str, float]:
    """Mean wall time to encode and to decode (with all its checks) one best message, the
    interpreter's share of every round of an agent, microseconds."""
    limits = Limits.of(scenario)
    plan = np.full((scenario.mpc.horizon_steps, 2), [0.1, 0.2])
    payload = encode_best(3, 7, 1, plan)
    numbers = range(0, scenario.ccpso.generations + 1)
    start = time.perf_counter()
    for _ in range(repeats):
        encode_best(3, 7, 1, plan)
    encode_s = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(repeats):
        decode_best(payload, robot=1, limits=limits, step=3, numbers=numbers, ahead=1)
    decode_s = time.perf_counter() - start
    wire = BestWire(limits)  # what an agent uses: the step's fixed bytes built once
    start = time.perf_counter()
    for _ in range(repeats):
        wire.encode(3, 7, 1, plan)
    wire_encode_s = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(repeats):
        wire.decode(payload, robot=1, step=3, numbers=numbers, ahead=1)
    wire_decode_s = time.perf_counter() - start
    return {
        "encode_us": encode_s / repeats * 1e6,
        "decode_us": decode_s / repeats * 1e6,
        "wire_encode_us": wire_encode_s / repeats * 1e6,
        "wire_decode_us": wire_decode_s / repeats * 1e6,
    }


def inprocess_run(scenario: Scenario) -> dict[str, float]:
    start = time.perf_counter()
    record = run_inprocess(scenario)
    wall_s = time.perf_counter() - start
    sim_s = scenario.step_count * scenario.run.dt_s
    robot_generations = int(record.generations.sum())
    return {
        "wall_s": wall_s,
        "simulated_s": sim_s,
        "real_time_factor": sim_s / wall_s,
        "us_per_robot_generation_batched": wall_s / robot_generations * 1e6,
        "E_T": float(record.E_T),
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m scripts.bench", description=__doc__)
    parser.add_argument(
        "--quick", action="store_true", help="a 20 s scenario instead of the paper's 100 s"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="the realtime benchmark (python -m scripts.bench_realtime with its defaults)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.realtime:
        from scripts import bench_realtime

        return bench_realtime.main([])
    scenario = default_scenario()
    if args.quick:
        scenario = with_overrides(scenario, duration_s=20.0)
    run_inprocess(with_overrides(scenario, duration_s=scenario.run.dt_s))  # compile, load caches
    before = read_cpu_times()
    results = {"generation_us_one_robot": generation_us_single_robot(scenario)}
    results.update({f"best_message_{k}": v for k, v in best_message_us(scenario).items()})
    results.update({f"inprocess_{k}": v for k, v in inprocess_run(scenario).items()})
    # What the hypervisor took meanwhile, beside the figures (left out where not measured).
    host_cpu = interval_shares_percent(before, read_cpu_times())
    results.update(host_cpu)
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        us = results["generation_us_one_robot"]
        print(f"one robot, 50 particles, N = 10, repair on: {us:.0f} us / generation")
        print(
            f"best message: {results['best_message_encode_us']:.1f} us to encode, "
            f"{results['best_message_decode_us']:.1f} us to decode and check "
            f"(an agent's BestWire: {results['best_message_wire_encode_us']:.1f} and "
            f"{results['best_message_wire_decode_us']:.1f} us)"
        )
        print(
            f"in-process, {results['inprocess_simulated_s']:.0f} s scenario, 5 robots: "
            f"{results['inprocess_wall_s']:.1f} s wall "
            f"({results['inprocess_real_time_factor']:.1f}x real time, "
            f"{results['inprocess_us_per_robot_generation_batched']:.0f} us per robot-generation)"
        )
        print(f"host CPU: {describe_shares(host_cpu)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
