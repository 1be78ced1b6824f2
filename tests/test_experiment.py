"""Campaigns: a tiny one end to end against its own records, bad input, the criterion."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT

from scripts import experiment
from world.model.convergence import (
    judge_error,
    judged_windows,
    reach_times,
    scenario_settled_max,
    scenario_windows,
)
from world.model.errors import error_norm, performance_index, robot_errors
from world.model.record import RunRecord
from world.model.scenario_file import default_scenario

TINY = """\
[run]
duration_s = 10.0
[ccpso]
particles = 10
generations = 8
"""
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def recomputed_error(record: RunRecord) -> np.ndarray:
    """e(t) from states, reference and scenario alone (not the record's stored error)."""
    scenario = record.resolved_scenario()
    t = np.arange(len(record.states)) * scenario.run.dt_s
    index, weight = scenario.neighbor_table()
    errors = robot_errors(
        record.states,
        scenario.offsets_at(t),
        scenario.reference.sample(t),
        index,
        weight,
        scenario.mu,
    )
    return error_norm(errors, np.asarray(scenario.mpc.q))


def test_tiny_campaign_summary_is_what_its_records_say(tmp_path: Path) -> None:
    scenario_file = tmp_path / "tiny.toml"
    scenario_file.write_text(TINY)
    out = tmp_path / "campaign"
    cases = ["ccpso", "ccpso-paper", "ccpso-paper-norepair", "sqp"]
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "scripts.experiment",
            "--scenario",
            str(scenario_file),
            "--runs",
            "2",
            "--cases",
            ",".join(cases),
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    by_case = {c["case"]: c for c in summary["cases"]}
    assert list(by_case) == cases
    with (out / "summary.csv").open() as f:
        csv_rows = {row["case"]: row for row in csv.DictReader(f)}
    for case in cases:
        # SQP draws no random numbers: one run stands for every seed.
        seeds = [0] if case == "sqp" else [0, 1]
        paths = sorted((out / "records" / case).glob("*.npz"))
        assert len(paths) == len(seeds)
        records = [RunRecord.load(p) for p in paths]
        assert sorted(r.resolved_scenario().run.seed for r in records) == seeds
        errors = [recomputed_error(r) for r in records]
        e_t = np.array([performance_index(e, 0.2) for e in errors])
        # The 10 s run has no switch in view: the one judged window is its last 5 s.
        tail = [e[round(5.0 / 0.2) :] for e in errors]
        converged = sum(bool(np.all(e <= 0.05)) for e in tail)
        compute_ms = 1e3 * np.concatenate([r.compute_s.ravel() for r in records])
        first_below = [0.2 * int(np.flatnonzero(e <= 0.05)[0]) for e in errors if (e <= 0.05).any()]
        # Settled: e(t) <= 0.005 on [5, 10] s, the inputs' mean change small on [5, 10) s.
        changes = [np.abs(np.diff(r.inputs, axis=0))[round(5.0 / 0.2) - 1 :] for r in records]
        settled = sum(
            bool(np.all(e <= 0.005) and d[..., 0].mean() <= 0.01 and d[..., 1].mean() <= 0.05)
            for e, d in zip(tail, changes, strict=True)
        )
        row = by_case[case]
        assert row["runs"] == len(seeds)
        assert row["settled"] == settled
        assert row["E_T_mean"] == pytest.approx(e_t.mean(), rel=1e-12)
        std = e_t.std(ddof=1) if len(e_t) > 1 else 0.0
        assert row["E_T_std"] == pytest.approx(std, rel=1e-9, abs=1e-15)
        assert row["E_T_min"] == pytest.approx(e_t.min(), rel=1e-12)
        assert row["E_T_max"] == pytest.approx(e_t.max(), rel=1e-12)
        assert row["converged"] == converged
        # Settled after 10 s: of a 10 s run only its last sample is judged so.
        assert row["held"] == sum(bool(e[-1] <= 0.05) for e in errors)
        assert row["settled_max"][0] == pytest.approx(max(e[-1] for e in errors), rel=1e-12)
        assert row["window_mean"] == pytest.approx(np.mean([e.mean() for e in tail]), rel=1e-12)
        assert row["window_max"] == pytest.approx(max(e.max() for e in tail), rel=1e-12)
        assert row["compute_ms_mean"] == pytest.approx(compute_ms.mean(), rel=1e-9)
        assert row["compute_ms_p99"] == pytest.approx(np.percentile(compute_ms, 99), rel=1e-9)
        assert row["compute_ms_mean"] > 0
        assert row["reach_count"] == [len(first_below)]
        if first_below:
            assert row["reach_s_mean"][0] == pytest.approx(np.mean(first_below), rel=1e-12)
        assert row["wall_s_mean"] > 0 and row["cpu_s_mean"] > 0
        for key in ("E_T_mean", "converged", "compute_ms_p99"):
            assert float(csv_rows[case][key]) == pytest.approx(float(row[key]), rel=1e-12)
    # The case settings reached the runs.
    sqp = RunRecord.load(out / "records" / "sqp" / "seed-0000.npz").resolved_scenario()
    norepair = RunRecord.load(
        out / "records" / "ccpso-paper-norepair" / "seed-0001.npz"
    ).resolved_scenario()
    assert sqp.mpc.optimizer == "sqp"
    assert not norepair.ccpso.repair and norepair.ccpso.particles == 10
    assert norepair.ccpso.polish_generations == 0
    assert len(summary["runs"]) == 7
    for name in (
        "fig3_trajectories.png",
        "fig4_error_repair.png",
        "fig5_ccpso_vs_sqp.png",
        "cases_error.png",
    ):
        assert (out / "figures" / name).read_bytes()[:8] == PNG_MAGIC, name


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--cases", "ccpso,nope"], "--cases: unknown case 'nope'"),
        (["--cases", ","], "--cases: give at least one case"),
        (["--runs", "0"], "--runs: must be a whole number >= 1, got '0'"),
        (["--runs", "many"], "--runs: must be a whole number >= 1, got 'many'"),
        (["--workers", "-1"], "--workers: must be a whole number >= 1"),
        (["--optimizer", "sqp"], "--optimizer, --no-repair, --no-polish: the cases set these"),
        (["--duration", "-1"], "run.duration_s: must be > 0"),
        (["--scenario", "/nonexistent/s.toml"], "cannot read scenario file"),
        (["--out", "{file}/sub"], "--out: cannot write to"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    args = [a.replace("{file}", str(blocker)) for a in args]
    with pytest.raises(SystemExit) as info:
        experiment.main([*args, "--out", str(tmp_path / "out")] if "--out" not in args else args)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err, err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "records").exists()


def test_every_case_sets_what_it_says() -> None:
    base = default_scenario()
    assert experiment.case_scenario(base, "sqp", 4).mpc.optimizer == "sqp"
    assert experiment.case_scenario(base, "sqp", 4).run.seed == 4
    assert not experiment.case_scenario(base, "ccpso-norepair", 0).ccpso.repair
    assert not experiment.case_scenario(base, "ccpso-cold", 0).ccpso.warm_start
    assert experiment.case_scenario(base, "ccpso-warm", 0).ccpso.warm_start
    assert not experiment.case_scenario(base, "ccpso-noreeval", 0).ccpso.reevaluate_bests
    assert experiment.case_scenario(base, "ccpso-clamp0.5", 0).ccpso.velocity_clamp == 0.5
    assert experiment.case_scenario(base, "sqp-2", 0).mpc.sqp_exchanges == 2
    assert experiment.case_scenario(base, "central", 0).mpc.optimizer == "central"
    assert experiment.case_scenario(base, "exact", 0).mpc.optimizer == "exact"
    for case in experiment.CASES:
        scenario = experiment.case_scenario(base, case, 0)
        if scenario.mpc.optimizer == "ccpso":
            assert scenario.ccpso.repair == ("norepair" not in case)
            assert (scenario.ccpso.polish_generations == 0) == ("paper" in case)


def test_judged_windows_of_the_paper_scenario() -> None:
    # Switch at 50 s, T = 2 s: [43, 48]; and the last 5 s, [95, 100].
    np.testing.assert_array_equal(scenario_windows(default_scenario()), [[43, 48], [95, 100]])
    # A switch whose window would end after the run is not judged; nor one at t = 0.
    np.testing.assert_array_equal(judged_windows([0.0, 50.0], 10.0, 2.0), [[5, 10]])
    # A window that would start before t = 0 starts at 0.
    np.testing.assert_array_equal(judged_windows([6.0], 20.0, 2.0), [[0, 4], [15, 20]])


def test_criterion_looks_only_inside_the_windows_ends_included() -> None:
    t = np.arange(501) * 0.2
    error = np.full(501, 0.01)
    error[:30] = 0.8  # the transient from the start
    error[243:250] = 0.2  # within T of the switch: the controller is already moving
    windows = scenario_windows(default_scenario())
    judged = judge_error(t, error, windows)
    assert judged.converged
    np.testing.assert_allclose(judged.window_max, [0.01, 0.01])
    for k, value in ((215, 0.06), (240, 0.06), (475, 0.051), (500, 0.06)):
        spiked = error.copy()
        spiked[k] = value
        judged = judge_error(t, spiked, windows)
        assert not judged.converged, k
        assert judged.max == value
    spiked = error.copy()
    spiked[[214, 241, 474]] = 1.0  # just outside the windows
    assert judge_error(t, spiked, windows).converged
    # Means: 26 samples in each window.
    spiked = error.copy()
    spiked[220] = 0.01 + 26 * 0.001
    judged = judge_error(t, spiked, windows)
    np.testing.assert_allclose(judged.window_mean, [0.011, 0.01])
    assert judged.mean == pytest.approx((0.011 * 26 + 0.01 * 26) / 52)
    assert math.isclose(judged.max, 0.036)


def test_reach_times_count_from_each_phase_start() -> None:
    t = np.arange(501) * 0.2
    error = np.full(501, 0.01)
    error[:36] = 0.5  # first e <= 0.05 at t = 7.2 s
    error[240:258] = 0.2  # rises before the switch at 50 s, first small again at 51.6 s
    np.testing.assert_allclose(reach_times(t, error, [0.0, 50.0]), [7.2, 1.6])
    error[250:] = 0.2  # never again after the switch
    assert np.isnan(reach_times(t, error, [0.0, 50.0])[1])
    assert np.isnan(reach_times(t, error, [120.0])[0])  # a phase after the run


def test_settled_max_looks_from_10_s_after_each_start_to_t_before_the_next() -> None:
    error = np.full(501, 0.01)
    error[49] = 0.9  # 9.8 s: still forming
    error[260] = 0.07  # 52 s: within 10 s of the switch
    error[241] = 0.5  # 48.2 s: within T of the switch
    error[300] = 0.06  # 60 s: should have held by then
    np.testing.assert_allclose(scenario_settled_max(default_scenario(), error), [0.01, 0.06])
