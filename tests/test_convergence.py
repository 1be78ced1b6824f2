"""The paper's scenario converges and settles (seeds 0-2): in every judged window e(t) <= 0.05,
and with the default polish e(t) <= 0.005 with the inputs still; the judges themselves."""

from __future__ import annotations

import math
import multiprocessing

import numpy as np
import pytest

from agents.inprocess import run_inprocess
from world.model.convergence import THRESHOLD, judge_run, judge_settling
from world.model.errors import min_distance
from world.model.scenario_file import default_scenario, with_overrides

SEEDS = (0, 1, 2)  # the campaign (docs/results.md) runs 30


def _judge(seed: int) -> tuple[int, float, list[float], bool, str]:
    scenario = with_overrides(default_scenario(), seed=seed)
    record = run_inprocess(scenario)
    verdict = judge_run(scenario, record.error)
    still = judge_settling(
        scenario, record.error, record.input_change_v_mps, record.input_change_omega_radps
    )
    return seed, float(record.error[0]), verdict.window_max.tolist(), still.settled, repr(still)


@pytest.mark.slow
def test_paper_scenario_with_repair_converges_and_settles_for_seeds_0_to_2() -> None:
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        results = pool.map(_judge, SEEDS)
    for seed, first, maxima, settled, still in results:
        print(f"seed {seed}: e(0) {first:.3f}, window maxima {maxima}, {still}")
        assert abs(first - 0.78) < 0.01
        assert max(maxima) <= THRESHOLD, f"seed {seed}: window maxima {maxima}"
        assert settled, f"seed {seed}: {still}"


def test_settling_judges_error_and_input_changes_in_half_open_windows() -> None:
    # Paper windows [43, 48] and [95, 100]; a flat run passes; one jump of omega inside a
    # window fails it; the same jump at t = 48 s (the input that answers the coming switch)
    # does not count; an error of 0.006 at 95 s fails it.
    scenario = default_scenario()
    steps, robots = scenario.step_count, scenario.robot_count
    error = np.full(steps + 1, 1e-4)
    still = np.zeros((steps, robots))
    assert judge_settling(scenario, error, still, still).settled
    jumpy = still.copy()
    jumpy[220:240:2] = 1.0  # 44-48 s, every other step, all robots: mean 0.5 rad/s
    judged = judge_settling(scenario, error, still, jumpy)
    assert not judged.settled
    np.testing.assert_allclose(judged.omega_change, [10 / 25, 0.0])
    at_switch = still.copy()
    at_switch[240] = 1.5  # t = 48 s
    assert judge_settling(scenario, error, still, at_switch).settled
    late = error.copy()
    late[475] = 0.006  # t = 95 s, the window's first sample
    assert not judge_settling(scenario, late, still, still).settled


def test_min_distance_against_every_pair() -> None:
    rng = np.random.default_rng(4)
    for count in (2, 5, 200):
        states = rng.uniform(-10, 10, (count, 3))
        pairs = [
            math.dist(states[i, :2], states[j, :2])
            for i in range(count)
            for j in range(i + 1, count)
        ]
        assert min_distance(states) == pytest.approx(min(pairs), rel=1e-12)
    assert math.isnan(min_distance(np.zeros((1, 3))))
