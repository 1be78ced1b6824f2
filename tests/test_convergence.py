"""The paper's scenario converges with repair (seeds 0-4): e(t) <= 0.05 in every judged window."""

from __future__ import annotations

import multiprocessing

import pytest

from agents.inprocess import run_inprocess
from world.model.convergence import THRESHOLD, judge_run
from world.model.scenario_file import default_scenario, with_overrides

SEEDS = (0, 1, 2, 3, 4)


def _judge(seed: int) -> tuple[int, float, list[float], list[float]]:
    scenario = with_overrides(default_scenario(), seed=seed)
    record = run_inprocess(scenario)
    verdict = judge_run(scenario, record.error)
    return seed, float(record.error[0]), verdict.window_mean.tolist(), verdict.window_max.tolist()


@pytest.mark.slow
def test_paper_scenario_with_repair_converges_for_seeds_0_to_4() -> None:
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        results = pool.map(_judge, SEEDS)
    for seed, first, means, maxima in results:
        print(f"seed {seed}: e(0) {first:.3f}, window means {means}, window maxima {maxima}")
        assert abs(first - 0.78) < 0.01
        assert max(maxima) <= THRESHOLD, f"seed {seed}: window maxima {maxima}"
