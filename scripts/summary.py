"""The one-screen summary at the end of a run, with only the lines that apply to its mode.

Every run: the scenario, E_T, e(t) at the start, the end and over the last 5 s, the repaired
share and the wall time. Real time adds deadlines, generations, refinements, input slack and
the machine's CPU shares; faults appear when some were injected or payloads were dropped; a
line for anything abnormal (missing inputs, stale bests in lockstep, restarts, lost agents).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from world.model.convergence import (
    SETTLED_ERROR,
    SETTLED_OMEGA_CHANGE_RADPS,
    SETTLED_V_CHANGE_MPS,
    judge_settling,
)
from world.model.record import RunRecord
from world.model.scenario import Scenario
from world.runtime.host_cpu import describe_shares, step_shares_percent, usable_cores


def summary(
    scenario: Scenario,
    record: RunRecord,
    wall_s: float,
    *,
    mode: str = "lockstep",
    startup_s: float | None = None,
    restarts: int = 0,
    memory: str | None = None,
    cores: str | None = None,
    agents_cpu: tuple[float, int] | None = None,
) -> str:
    """The summary's lines for a run of `mode` ("lockstep", "realtime" or "inproc").
    agents_cpu: the agents' CPU seconds from every process being ready to the telemetry of
    step k, and k."""
    lines = _core_lines(scenario, record, wall_s)
    if startup_s is not None:
        lines.append(f"startup       {startup_s:.2f} s until every process was ready")
    if memory is not None:
        lines.append(f"memory        {memory}, when every process was ready")
    if cores is not None:
        lines.append(f"cores         {cores} (--pin never: wherever the OS puts them)")
    if agents_cpu is not None:
        lines += agents_cpu_lines(scenario, record, *agents_cpu, realtime=mode == "realtime")
    if mode == "realtime":
        lines += realtime_lines(record)
    else:
        lines += _lockstep_lines(record)
    faults = scenario.faults.drop_best_fraction + scenario.faults.delay_best_fraction > 0
    if faults or int(record.dropped_messages) > 0:
        lines.append(
            f"faults        {int(record.injected_drops.sum())} bests dropped, "
            f"{int(record.injected_delays.sum())} delayed; {int(record.dropped_messages)} "
            "bad or stale payloads ignored"
        )
    if restarts:
        lines.append(f"restarts      {restarts}")
    if str(record.incomplete):  # a record of the steps done is no finished run
        steps = f"{len(record.inputs)} of {scenario.step_count} steps"
        lines.append(f"incomplete    {steps}: {record.incomplete}")
    return "\n".join(lines)


def files_lines(out: Path, recording: Path | None = None) -> list[str]:
    """What the run wrote, and the command that opens the recording."""
    lines = [f"record        {out}"]
    if recording is not None:
        lines.append(f"recording     {recording}  (open it: rerun {recording})")
    return lines


def _core_lines(scenario: Scenario, record: RunRecord, wall_s: float) -> list[str]:
    sim_s = len(record.inputs) * scenario.run.dt_s
    last_5_s = record.error[-round(5 / scenario.run.dt_s) - 1 :]
    return [
        f"robots        {scenario.robot_count} ({scenario.mpc.optimizer}, "
        f"repair {'on' if scenario.ccpso.repair else 'off'}, seed {scenario.run.seed})",
        f"simulated     {sim_s:.1f} s in {len(record.inputs)} steps of {scenario.run.dt_s} s",
        f"E_T           {float(record.E_T):.4f}",
        f"e(0)          {record.error[0]:.4f}",
        f"e(t_f)        {record.error[-1]:.4f}",
        f"max e(t), last 5 s  {last_5_s.max():.4f}",
        f"plans repaired      {100 * record.repaired.mean():.1f} %",
        *settling_lines(scenario, record),
        f"wall time     {wall_s:.2f} s (real-time factor {sim_s / max(wall_s, 1e-9):.2f}x)",
    ]


def settling_lines(scenario: Scenario, record: RunRecord) -> list[str]:
    """Settled or not (the judged windows' e(t) and input changes against their bars), how
    close two robots came, and the Nash gap when the run computed it."""
    still = judge_settling(
        scenario, record.error, record.input_change_v_mps, record.input_change_omega_radps
    )
    lines = [
        f"settled       {'yes' if still.settled else 'no'}: in the judged windows e(t) max "
        f"{np.nanmax(still.error_max):.2g} (bar {SETTLED_ERROR:g}), mean |dv| "
        f"{np.nanmax(still.v_change):.2g} m/s ({SETTLED_V_CHANGE_MPS:g}), mean |dw| "
        f"{np.nanmax(still.omega_change):.2g} rad/s ({SETTLED_OMEGA_CHANGE_RADPS:g})"
    ]
    distance = record.min_distance_m
    if np.isfinite(distance).any():
        k = int(np.nanargmin(distance))
        lines.append(
            f"min distance  {distance[k]:.3f} m between two robots (t = "
            f"{k * scenario.run.dt_s:.1f} s)"
        )
    gaps = record.nash_gap[np.isfinite(record.nash_gap)]
    if gaps.size:
        lines.append(f"Nash gap      mean {gaps.mean():.2g}, max {gaps.max():.2g} per robot-step")
    return lines


def agents_cpu_lines(
    scenario: Scenario, record: RunRecord, cpu_s: float, k: int, *, realtime: bool
) -> list[str]:
    """The agents' CPU time per generation they reported in steps 0..k (all their threads:
    the search, the exchange, Zenoh's); in real time, beside what the machine's cores give
    each robot-generation when every robot runs all L in every period."""
    generations = int(record.generations[: k + 1].sum())
    if generations == 0:
        return []
    line = f"agents' CPU   {1e6 * cpu_s / generations:.0f} µs per robot-generation, all threads"
    if realtime:
        cores = usable_cores()
        robots, full = scenario.robot_count, scenario.ccpso.generations
        budget_us = 1e6 * cores * scenario.run.dt_s / (robots * full)
        line += (
            f" ({cores} cores give {budget_us:.0f} µs for all {full} of {robots} robots every "
            f"{scenario.run.dt_s:g} s)"
        )
    return [line]


def _lockstep_lines(record: RunRecord) -> list[str]:
    """Lockstep has no deadlines: only what went wrong, if anything did."""
    lines = []
    missing = int(record.input_missing.sum())
    if missing:
        lines.append(f"inputs missing {missing} robot-steps followed their plan's tail")
    stale = int(record.stale_bests.sum())
    if stale:
        lines.append(f"stale bests   {stale} (a round went on without a neighbour's best)")
    return lines


def realtime_lines(record: RunRecord) -> list[str]:
    """Deadlines and generations of a real-time run (per robot-step), and the machine."""
    gens = record.generations[~record.input_missing]
    return [
        f"deadlines met {int(record.deadline_met.sum()):,} of {record.deadline_met.size:,} "
        f"robot-steps ({_percent(record.deadline_met.mean())}), "
        f"inputs missing {int(record.input_missing.sum())}",
        f"generations   mean {gens.mean() if gens.size else 0:.1f}, "
        f"min {gens.min() if gens.size else 0} per robot-step",
        f"refined       {100 * record.refined.mean():.1f} % of robot-steps applied a "
        f"refinement of their first report; {int(record.refinement_late.sum())} came too late",
        f"stale bests   {int(record.stale_bests.sum())}, world tick late max "
        f"{1000 * float(record.tick_late_s.max(initial=0.0)):.1f} ms",
        _slack_line(record.input_slack_s),
        *host_cpu_lines(record),
    ]


def _percent(fraction: float) -> str:
    """A percentage that reads 100 % only when it is (99.98 % is not rounded up)."""
    return "100 %" if fraction == 1.0 else f"{min(100 * fraction, 99.99):.2f} %"


def _slack_line(slack_s: np.ndarray) -> str:
    """How early the reports that came in time reached the world: what the margin left."""
    slack_s = slack_s[np.isfinite(slack_s)]
    if not slack_s.size:
        return "input slack   - (no report in time)"
    low, median = 1000 * np.quantile(slack_s, [0.0, 0.5])
    return f"input slack   min {low:.1f} ms, median {median:.1f} ms before the tick"


def host_cpu_lines(record: RunRecord) -> list[str]:
    """How much of the machine's CPU time the hypervisor took and how much stayed idle (the
    same code reaches fewer generations on a robbed machine); with missed deadlines, the steal
    of the steps that missed one against that of the steps that met all."""
    lines = [
        f"host CPU      {describe_shares(step_shares_percent(record.cpu_stolen, record.cpu_idle))}"
    ]
    measured = np.isfinite(record.cpu_stolen)
    all_met = record.deadline_met.all(axis=1)
    missed_steps, met_steps = measured & ~all_met, measured & all_met
    if missed_steps.any():
        count = int(missed_steps.sum())
        met = f"{100 * record.cpu_stolen[met_steps].mean():.1f} %" if met_steps.any() else "-"
        lines.append(
            f"              {count} step{'s' if count > 1 else ''} with a missed deadline: "
            f"{100 * record.cpu_stolen[missed_steps].mean():.1f} % stolen, the other steps {met}"
        )
    return lines
