"""Realtime refinement: an agent reports at its safe stop, goes on with the same search while
the tick is ahead, and sends a final report that the world applies in place of the first.

The search split in two is the search run through; the world keeps a robot's first report
until its final one, refuses a second final one, and tells a late refinement from a late input;
refining rounds never wait; a realtime run with a short first phase refines most of its steps.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import Processes, ScenarioFile, assert_complete, small_scenario
from mailboxes import BUDGET_S, deliver, mailbox_with_neighbours, timed_round

from agents.inprocess import batch_exchange, run_inprocess
from agents.mpc.ccpso import CcpsoSearch
from agents.mpc.problem import step_problem
from agents.mpc.solver import robot_rng, solve_step
from agents.runtime.clock import REFINE_MARGIN_S, GenerationClock
from agents.runtime.options import AgentOptions
from world.model.record import RunRecord
from world.model.scenario_file import default_scenario
from world.runtime.keys import KeySpace, new_run_id
from world.runtime.options import RunOptions
from world.runtime.process import World
from world.runtime.session import RunFailedError, StopFlag
from world.runtime.wire import StepReport, encode_report


def search_of(scenario, robots):
    problem = step_problem(scenario, 0, np.array(scenario.initial), robots)
    previous = np.zeros((len(robots), scenario.mpc.horizon_steps, 2))
    rngs = [robot_rng(scenario.run.seed, j) for j in robots]
    exchange = batch_exchange(*scenario.neighbor_table())
    return problem, previous, rngs, exchange


def test_a_search_stopped_and_resumed_is_the_search_run_through() -> None:
    """Stopping at generation 6, asking for the answer, then going on gives the same bits as
    one uninterrupted solve_step; the answer taken at the stop is not changed by going on."""
    scenario = small_scenario(robots=3)
    robots = (0, 1, 2)
    whole = solve_step(scenario, *search_of(scenario, robots))
    search = CcpsoSearch(scenario, *search_of(scenario, robots))
    search.run(lambda generation: generation > 6)
    first = search.result()
    first_plan = first.plan.copy()
    assert search.generations == 6 and not search.complete
    assert np.isnan(first.cost_history[:, 6:]).all()
    search.run()
    final = search.result()
    assert search.complete and (final.generations == scenario.ccpso.generations).all()
    for name in ("plan", "cost", "terminal_residual", "opening_residual", "cost_history"):
        np.testing.assert_array_equal(getattr(final, name), getattr(whole, name), name)
    np.testing.assert_array_equal(first.plan, first_plan)
    assert np.isnan(first.cost_history[:, 6:]).all()


def test_a_refining_round_never_waits_and_counts_what_it_lacks_as_stale() -> None:
    options = AgentOptions(mode="realtime", round_budget_s=BUDGET_S, max_lag=2)
    mailbox = mailbox_with_neighbours(options)
    deliver(mailbox, 1, 3)
    deliver(mailbox, 4, 5)
    mailbox.refining = True
    took_s, speeds = timed_round(mailbox, 9)  # wants 7: neither neighbour has it
    assert took_s < BUDGET_S / 2
    assert speeds.tolist() == [0.03, 0.05] and mailbox.stale == 2  # each one's newest


ROBOTS = 3


def world_of() -> World:
    world = World(
        default_scenario(ROBOTS),
        KeySpace(new_run_id()),
        StopFlag(),
        options=RunOptions(mode="realtime"),
    )
    world.running = True
    return world


def report(k: int, robot: int, generations: int, *, final: bool, v: float = 0.1) -> StepReport:
    horizon = default_scenario(ROBOTS).mpc.horizon_steps
    plan = np.zeros((horizon, 2))
    plan[:, 0] = v
    history = np.full(default_scenario(ROBOTS).ccpso.generations, np.nan)
    history[:generations] = 1.0
    return StepReport(
        k=k,
        robot=robot,
        input=plan[0],
        plan=plan,
        repaired=True,
        terminal_residual=0.0,
        opening_residual=0.0,
        generations=generations,
        cost=1.0,
        nash_gap=np.nan,
        cost_history=history,
        compute_s=0.01,
        final=final,
    )


def arrive(
    world: World, sent: StepReport, at_s: float, *, step: int, deadline: float | None = None
) -> None:
    world._handle(("data", sent.robot, (encode_report(sent), at_s)), step=step, deadline=deadline)


def test_the_world_applies_the_final_report_in_place_of_the_first() -> None:
    world = world_of()
    world.reports, world.received, world.refined = {}, {}, set()
    tick = time.perf_counter()
    arrive(world, report(0, 0, 20, final=False, v=0.1), tick + 0.10, step=0)
    arrive(world, report(0, 0, 35, final=True, v=0.2), tick + 0.19, step=0)
    arrive(world, report(0, 1, 100, final=True), tick + 0.12, step=0)
    arrive(world, report(0, 2, 15, final=False, v=0.3), tick + 0.11, step=0)
    arrive(world, report(0, 2, 15, final=True, v=0.3), tick + 0.18, step=0)  # nothing gained
    arrive(world, report(0, 1, 100, final=True), tick + 0.13, step=0)  # a second final one
    assert world.drops.bad == 1
    world._apply(0, tick + 0.2)
    rows = world.loop.rows
    assert world.loop.inputs[0, :, 0].tolist() == pytest.approx([0.2, 0.1, 0.3])
    assert rows["generations"][0].tolist() == [35, 100, 15]
    assert rows["refined"][0].tolist() == [True, False, False]
    # The input slack is the first report's: the one that was safe.
    assert world.loop.rows["input_slack_s"][0].tolist() == pytest.approx([0.10, 0.08, 0.09])


def test_a_refinement_after_the_tick_is_ignored_and_not_counted_as_a_late_input() -> None:
    world = world_of()
    world.reports, world.received, world.refined = {}, {}, set()
    tick = time.perf_counter()
    arrive(world, report(0, 0, 20, final=False), tick + 0.10, step=0)
    for robot in (1, 2):
        arrive(world, report(0, robot, 100, final=True), tick + 0.10, step=0)
    world._apply(0, tick + 0.2)
    arrive(world, report(0, 0, 40, final=True), tick + 0.21, step=1)  # its refinement, late
    arrive(world, report(0, 1, 100, final=True), tick + 0.21, step=1)  # late, and not one
    late = world.loop.rows["refinement_late"]
    assert late[0].tolist() == [True, False, False] and world.late_reports == 1
    assert world.loop.rows["generations"][0, 0] == 20 and not world.loop.rows["refined"][0, 0]
    # A robot-step late as a whole counts once, its first and its final report alike; after
    # the run (the agents leaving), a report of any step is late.
    arrive(world, report(0, 2, 10, final=False), tick + 0.22, step=1)
    arrive(world, report(0, 2, 30, final=True), tick + 0.23, step=1)
    arrive(world, report(1, 2, 30, final=True), tick + 0.43, step=world.scenario.step_count)
    assert int(late.sum()) == 1 and world.late_reports == 3
    assert world.drops.bad == 0
    assert world.record().refinement_late[0].tolist() == [True, False, False]


def test_a_report_stamped_after_the_deadline_is_late_though_the_world_found_it_queued() -> None:
    """A world thread that wakes late (a stall) finds reports queued that came after the tick:
    they are late, as if they had come after its wait; one a microsecond before is in time."""
    world = world_of()
    world.reports, world.received, world.refined = {}, {}, set()
    tick = time.perf_counter()
    deadline = tick + 0.2
    arrive(world, report(0, 0, 100, final=True), deadline + 0.005, step=0, deadline=deadline)
    arrive(world, report(0, 1, 20, final=False), tick + 0.10, step=0, deadline=deadline)
    arrive(world, report(0, 1, 60, final=True), deadline + 0.002, step=0, deadline=deadline)
    arrive(world, report(0, 2, 100, final=True), deadline - 1e-6, step=0, deadline=deadline)
    world._apply(0, deadline)
    rows = world.loop.rows
    assert rows["input_missing"][0].tolist() == [True, False, False]
    assert rows["refinement_late"][0].tolist() == [False, True, False]
    assert rows["generations"][0].tolist() == [0, 20, 100]
    assert world.late_reports == 1 and world.drops.bad == 0
    assert world.loop.rows["input_slack_s"][0, 1:].tolist() == pytest.approx([0.10, 1e-6], abs=1e-9)
    # Its refinement, if it comes in the next step, is not counted twice.
    arrive(world, report(0, 0, 100, final=True), deadline + 0.01, step=1)
    assert world.late_reports == 1


def test_a_world_waits_for_the_final_report_of_a_robot_that_refines() -> None:
    """_collect returns once every roster robot's report is final, not at the first ones, and
    at the deadline when a final one does not come."""
    world = world_of()
    world.presence.alive.update(range(ROBOTS))
    for finals in (range(ROBOTS), range(ROBOTS - 1)):
        for robot in range(ROBOTS):
            queue(world, report(0, robot, 9, final=False))
        for robot in finals:
            queue(world, report(0, robot, 30, final=True))
        start = time.perf_counter()
        world._collect(0, start + 0.5)
        took_s = time.perf_counter() - start
        if len(finals) == ROBOTS:
            assert took_s < 0.25 and all(sent.final for sent in world.reports.values())
        else:
            assert took_s >= 0.5 and not world.reports[ROBOTS - 1].final


def queue(world: World, sent: StepReport) -> None:
    world.inbox.on_timed_sample(sent.robot)(_Sample(encode_report(sent)))


@dataclasses.dataclass
class _Sample:
    payload: bytes


def test_a_realtime_run_with_a_short_first_phase_refines_its_steps(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    """A margin that leaves the agents 10 ms of each 200 ms step before their report (the
    paper's 50 particles and 100 generations take longer): with refinement they go on with
    the step's generations after it, without they stop there; every input in time."""
    # The small realtime scenario with the paper's optimiser (50 particles, 100 generations).
    scenario = scenario_file(duration_s=3.0, particles=None, generations=None, name="refine.toml")
    assert "[ccpso]" not in scenario.read_text()
    flags = ("--scenario", str(scenario), "--margin", "0.19")
    means = {}
    for variant in ((), ("--no-refine",)):
        record = processes.run_realtime(tmp_path / "run.npz", *flags, *variant, timeout_s=90)
        assert_complete(record, 15)
        assert not record.input_missing.any() and record.deadline_met.all()
        means[variant] = float(record.generations.mean())
        if variant:
            assert not record.refined.any()
        else:
            assert record.refined.mean() >= 0.5, record.refined
    print(f"generations per robot-step, refined and not: {means}")
    assert means[()] > means[("--no-refine",)] + 10, means


def test_records_say_which_plans_were_refined_and_older_records_load_without(
    tmp_path: Path,
) -> None:
    record = run_inprocess(small_scenario(robots=3, duration_s=0.4))
    older = {f.name: getattr(record, f.name) for f in dataclasses.fields(record)}
    for name in ("refined", "refinement_late"):
        assert getattr(record, name).shape == (2, 3) and not getattr(record, name).any()
        del older[name]
    np.savez(tmp_path / "older.npz", **older)
    loaded = RunRecord.load(tmp_path / "older.npz")
    for name in ("refined", "refinement_late"):
        assert getattr(loaded, name).shape == (2, 3) and getattr(loaded, name).dtype == bool
        assert not getattr(loaded, name).any()


def test_an_agent_refines_only_after_its_first_step_and_while_the_tick_is_ahead() -> None:
    """No refinement before a finish has been timed; then only while a generation (x 1.5),
    the finish and REFINE_MARGIN_S fit before the tick."""
    clock = GenerationClock()
    now = time.perf_counter()
    clock.begin(now + 100.0, tick=now + 100.03)
    assert not clock.can_refine()  # the first step: no finish timed
    clock.reported()
    clock.begin(now + 100.0, tick=now + 100.03)
    clock.slowest_s, clock.finish_s = 0.001, 0.001
    assert clock.can_refine() and not clock.stop_refining(5)
    clock.slowest_s = 100.0  # a generation that would end past the tick
    assert not clock.can_refine() and clock.stop_refining(5)
    clock.slowest_s = 0.001
    clock.begin(now - 0.2, tick=time.perf_counter() + REFINE_MARGIN_S / 2)  # the tick is near
    assert not clock.can_refine()


def test_refinement_is_paced_by_its_own_generations_not_the_searchs_slowest() -> None:
    """The search's slowest generation (a round that waited for a neighbour) decides whether an
    agent starts refining; how near the tick it goes on is its own generations' pace, at least
    the search's median generation."""
    clock = GenerationClock()
    now = time.perf_counter()
    clock.begin(now + 1.0, tick=now + 1.03)
    clock.reported()
    clock.begin(now + 1.0, tick=now + 1.03)
    clock.searched_s, clock.slowest_s, clock.finish_s = [0.002] * 9 + [0.5], 0.5, 0.001
    assert clock.can_refine()  # 1.5 x 0.5 s and the finish fit before the tick
    clock.resume()
    assert clock.refine_pace_s() == 0.002
    assert not clock.stop_refining(10)
    exchange = clock.timed(lambda number, plans: plans)
    clock.last -= 0.1  # a refinement generation that took 0.1 s
    exchange(11, np.zeros((1, 10, 2)))
    assert clock.refine_pace_s() == pytest.approx(0.1, abs=0.05)
    assert clock.slowest_s == 0.5 and len(clock.searched_s) == 10  # the search's stay as they were
    clock.begin(now + 1.0, tick=now + 1.03)  # the next step starts afresh
    assert not clock.refining and clock.searched_s == [] and clock.refine_pace_s() == 0.0


def test_two_final_reports_of_one_step_fail_a_lockstep_run_and_are_dropped_in_realtime() -> None:
    lockstep = World(default_scenario(ROBOTS), KeySpace(new_run_id()), StopFlag())
    lockstep.running = True
    lockstep.reports, lockstep.received, lockstep.refined = {}, {}, set()
    tick = time.perf_counter()
    arrive(lockstep, report(0, 1, 100, final=True), tick, step=0)
    with pytest.raises(RunFailedError, match="two final reports of step 0 from robot 1"):
        arrive(lockstep, report(0, 1, 100, final=True, v=0.4), tick, step=0)
    realtime = world_of()
    realtime.reports, realtime.received, realtime.refined = {}, {}, set()
    arrive(realtime, report(0, 1, 100, final=True), tick, step=0)
    arrive(realtime, report(0, 1, 100, final=True, v=0.4), tick, step=0)
    assert realtime.drops.bad == 1 and realtime.reports[1].input[0] == pytest.approx(0.1)
