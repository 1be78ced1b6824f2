"""Seeded fault injection on real processes: dropped best messages, counted in the record.

Lockstep with a small swarm (cheap steps): a round waits for a neighbour's best only up to the
round budget, so a dropped message costs a stale plan, not a deadlock.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from helpers import Processes, ScenarioFile, finish, group_gone

from world.model.convergence import THRESHOLD
from world.model.record import RunRecord

FAULTS = "[faults]\ndrop_best_fraction = 0.2\n"  # seeded

# Converged, for this small swarm under 20 % drops: e(t) falls to THRESHOLD (0.05, the core
# criterion) after the start, and over the last 5 s it averages at most CONVERGED_MEAN and never
# exceeds BOUNDED. Without faults this 3-robot, 12-particle scenario hovers there between 0.018
# and 0.066, mean 0.046 (in-process, measured), so 0.05 throughout is not a bar even a
# fault-free run clears. With the drops, which bests a round gets depends on timing: ten runs
# gave a last-5-s mean of 0.036-0.078 and a max of 0.066-0.152 (a single late bump; a bound of
# 0.15 on the max failed once), so the mean carries the judgement and the max only bounds it.
CONVERGED_MEAN = 2 * THRESHOLD
BOUNDED = 4 * THRESHOLD


def test_twenty_percent_of_bests_dropped_the_run_completes_and_converges(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    toml = scenario_file(
        duration_s=20.0, seed=3, particles=12, generations=40, tables=FAULTS, name="faults.toml"
    )
    out = tmp_path / "run.npz"
    proc = processes.launch("--scenario", str(toml), "--out", str(out))
    code, stdout, stderr = finish(proc, timeout_s=150)
    assert code == 0, stderr[-3000:]
    assert group_gone(proc.pid)  # no agent or world left behind
    record = RunRecord.load(out)
    assert len(record.inputs) == 100 and not record.input_missing.any()
    sent = record.generations.sum(axis=0) + 100  # bests of numbers 0..L per step
    fraction = record.injected_drops / sent
    assert np.all(np.abs(fraction - 0.2) < 0.05), fraction
    assert record.stale_bests.sum() > 0
    tail = record.error[-26:]  # the last 5 s
    print(
        f"drops {record.injected_drops.tolist()}, e(t) last 5 s mean {tail.mean():.3f}, "
        f"max {tail.max():.3f}"
    )
    assert tail.mean() <= CONVERGED_MEAN and tail.max() <= BOUNDED
    assert record.error[10:].min() <= THRESHOLD
    assert "bests dropped" in stdout


def test_fault_flags_are_validated(processes: Processes) -> None:
    code, _, stderr = processes.run_launcher("--drop-best", "1.5", listen=False, timeout_s=60)
    assert code == 2 and "faults.drop_best_fraction: must be in [0, 1]" in stderr
