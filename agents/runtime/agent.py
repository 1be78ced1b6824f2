"""The agent process: one robot's controller, in synchronous rounds with its neighbours.

It needs only the run's endpoint, run id and robot index: it waits for the world's liveliness
token, fetches the resolved scenario from the world's queryable, subscribes to its own state,
its neighbours' states and their bests (nothing else), and declares `alive`; once it sees its
neighbours' `alive` tokens (so they hold its subscriptions and it holds theirs) it declares
`ready`. Each step it waits for the states at t_k, runs the controller with an exchange that
publishes its plan of number l and waits for its neighbours' plans of the same number, and sends
its report (input and record fields) to the world. In realtime, from its second step, an agent
that stopped short of L generations goes on refining after that report and sends a final one
(see `_refine`). Its rooms: `mailbox` (what it receives, its rounds), `clock` (the anytime
stop), `faults` (seeded fault injection), `options` (how it keeps time).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import time
from collections.abc import Callable

import numpy as np
import zenoh

from agents.mpc.problem import step_problem
from agents.mpc.solver import (
    Exchange,
    StepSolver,
    StepTiming,
    robot_rng,
    solve_step,
    start_step,
)
from agents.runtime.clock import GenerationClock
from agents.runtime.faults import FaultyPublisher
from agents.runtime.mailbox import STALL_ALARM_S, Mailbox, ResyncError
from agents.runtime.options import AgentOptions, agent_options
from agents.runtime.trace import RoundTrace, round_trace
from world.model.plant import aged_plan
from world.model.scenario import Scenario
from world.model.steps import StepReport, StepResult, report_from_result
from world.runtime.cli import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, EXIT_STOPPED
from world.runtime.codec import DropCounter, WireError
from world.runtime.keys import KeySpace
from world.runtime.options import RunOptions
from world.runtime.served import ServedRun, decode_served_run
from world.runtime.session import (
    Inbox,
    Presence,
    RunFailedError,
    StopFlag,
    StopRequestedError,
    closing,
    freeze_heap,
    open_session,
)
from world.runtime.wire import encode_report

log = logging.getLogger("agent")

REJOIN_WAIT_S = 1.0
# Agents run below the world and the router (nice 0), which keep the clock and carry the
# messages (docs/decisions.md, "Agents at nice +5"); in real time also as SCHED_BATCH.
AGENT_NICENESS = 5


class RobotIndexError(Exception):
    """The robot index is not one of the run's robots."""


def fetch_scenario(
    session: zenoh.Session, keys: KeySpace, drops: DropCounter, stop: StopFlag, deadline: float
) -> ServedRun:
    """The resolved scenario and the run's options from the world's queryable (whose token is
    already seen)."""
    while time.perf_counter() < deadline:
        stop.check()
        for reply in session.get(keys.scenario(), timeout=1.0):
            if reply.ok is None:
                continue
            try:
                served = decode_served_run(reply.ok.payload, run_id=keys.run_id)
                RunOptions.from_wire(served.options)  # the checks: a bad map is dropped too
                return served
            except WireError as exc:
                drops.drop(keys.scenario(), exc)
    raise RunFailedError("no scenario from the world's queryable")


def run_agent(
    keys: KeySpace,
    robot: int,
    config: zenoh.Config,
    *,
    startup_timeout_s: float,
    stop: StopFlag,
    world_grace_s: float = 3.0,
) -> int:
    """Run robot `robot` of the run until its end or a signal; the exit code.

    world_grace_s: how long the world's token may be gone (a link lost and coming back)
    before this agent gives up."""
    lower_priority()  # before Zenoh's threads start: they inherit it
    try:
        session = open_session(config, one_zenoh_thread=True)
    except zenoh.ZError as exc:
        log.error("cannot open a Zenoh session: %s", str(exc).split(" at ")[0])
        return EXIT_FAILED
    try:
        with closing(session, log):
            _run(session, keys, robot, startup_timeout_s, stop, world_grace_s)
    except StopRequestedError as exc:
        log.warning("stopped by %s", exc)
        return EXIT_STOPPED
    except RunFailedError as exc:
        log.error("%s", exc)
        return EXIT_FAILED
    except RobotIndexError as exc:
        log.error("%s", exc)
        return EXIT_BAD_INPUT
    return EXIT_OK


def lower_priority() -> None:
    """This process below the world and the router: AGENT_NICENESS (no privilege needed)."""
    try:
        os.nice(AGENT_NICENESS)
    except OSError as exc:
        log.warning("cannot lower this agent's priority: %s", exc)


def batch_scheduling() -> None:
    """Every thread of this process SCHED_BATCH where Linux has it (no privilege needed), for a
    real-time run: a woken agent does not preempt the one computing. Not in lockstep, whose
    rounds are latency, each hop a woken thread (docs/decisions.md, "Lockstep agents are not
    SCHED_BATCH")."""
    if not hasattr(os, "SCHED_BATCH"):
        return
    try:
        for task in os.listdir("/proc/self/task"):  # Zenoh's threads are running already
            os.sched_setscheduler(int(task), os.SCHED_BATCH, os.sched_param(0))
    except OSError as exc:
        log.warning("cannot make this agent SCHED_BATCH: %s", exc)


def _run(
    session: zenoh.Session,
    keys: KeySpace,
    robot: int,
    startup_timeout_s: float,
    stop: StopFlag,
    world_grace_s: float,
) -> None:
    inbox, presence, drops = Inbox(), Presence(keys), DropCounter(log)
    deadline = time.perf_counter() + startup_timeout_s
    watch = session.liveliness().declare_subscriber(
        keys.presence(), inbox.on_presence, history=True
    )
    scenario, options = _join(session, keys, robot, inbox, presence, drops, stop, deadline)
    options = dataclasses.replace(options, world_grace_s=world_grace_s)
    if options.mode == "realtime":
        batch_scheduling()  # threads started from now on inherit it
    mailbox = Mailbox(
        robot=robot,
        scenario=scenario,
        keys=keys,
        inbox=inbox,
        presence=presence,
        drops=drops,
        stop=stop,
        options=options,
    )
    # Step 0's states come once every agent is ready: as long as the start-up may take.
    mailbox.stall_alarm_s = max(STALL_ALARM_S, startup_timeout_s)
    trace = round_trace(robot)
    if trace is not None:
        mailbox.traced(trace)
    subscribers, best_pub, report_pub = _declare(
        session, keys, robot, scenario, inbox, options, timed_bests=trace is not None
    )
    alive = session.liveliness().declare_token(keys.alive_robot(robot))
    # A restarted robot's neighbours may be dead: it waits for them only briefly.
    neighbors = scenario.neighbors[robot]
    until = time.perf_counter() + REJOIN_WAIT_S if options.rejoin else deadline
    done = mailbox.wait_for(lambda: all(i in presence.alive for i in neighbors), until)
    if not done and not options.rejoin:
        missing = sorted(set(neighbors) - presence.alive)
        raise RunFailedError(f"neighbours {missing} not alive after {startup_timeout_s:g} s")
    warm_up(scenario, robot)
    freeze_heap()
    ready = session.liveliness().declare_token(keys.ready_robot(robot))
    try:
        _steps(scenario, robot, mailbox, best_pub, report_pub)
    finally:
        if trace is not None:
            trace.save()
        best_pub.close()
        inbox.close()
        if drops.bad:  # stale ones are expected: in realtime every step ends with some
            log.warning("%s", drops.summary())
        for entity in (ready, alive, best_pub.publisher, report_pub, *subscribers, watch):
            entity.undeclare()


def _join(
    session: zenoh.Session,
    keys: KeySpace,
    robot: int,
    inbox: Inbox,
    presence: Presence,
    drops: DropCounter,
    stop: StopFlag,
    deadline: float,
) -> tuple[Scenario, AgentOptions]:
    """Wait for the world's token, fetch the scenario and the run's options; check the index."""
    while not presence.world:
        event = inbox.get(stop, deadline)
        if event is None:
            raise RunFailedError(f"no world for run {keys.run_id!r} before the start-up timeout")
        presence.update(event[1], event[2])
    served = fetch_scenario(session, keys, drops, stop, deadline)
    scenario = served.scenario
    if not 0 <= robot < scenario.robot_count:
        last = scenario.robot_count - 1
        raise RobotIndexError(f"--robot: run {keys.run_id!r} has robots 0..{last}, got {robot}")
    run = RunOptions.from_wire(served.options)
    return scenario, agent_options(run, scenario, world_grace_s=0.0, rejoin=served.running)


def _declare(
    session: zenoh.Session,
    keys: KeySpace,
    robot: int,
    scenario: Scenario,
    inbox: Inbox,
    options: AgentOptions,
    *,
    timed_bests: bool = False,
) -> tuple[list, FaultyPublisher, zenoh.Publisher]:
    """Subscribe to its own and its neighbours' states and the neighbours' bests (nothing
    else; timed_bests: with the time each came, for a RoundTrace); declare its best and report
    publishers."""
    neighbors = scenario.neighbors[robot]
    subscribers = [
        session.declare_subscriber(
            keys.state(j),
            (inbox.on_timed_sample if j == robot else inbox.on_sample)(("state", j)),
        )
        for j in (robot, *neighbors)
    ]
    if options.exact_rounds:
        # Each round waits for these bests: the main thread takes them from Zenoh itself.
        for i in neighbors:
            subscribers.append(inbox.channel(session, keys.best(i), ("best", i), timed=timed_bests))
    else:
        on_best = inbox.on_timed_sample if timed_bests else inbox.on_sample
        for i in neighbors:
            subscribers.append(session.declare_subscriber(keys.best(i), on_best(("best", i))))
    block = zenoh.CongestionControl.BLOCK
    # Realtime rounds take bests up to max_lag generations old, so a best may wait for Zenoh's
    # 1 ms batching rather than wake the Zenoh thread for every put; lockstep rounds wait for
    # each best, so there it is sent at once.
    express = options.mode != "realtime"
    best_pub = FaultyPublisher(
        session.declare_publisher(keys.best(robot), congestion_control=block, express=express),
        scenario,
        robot,
    )
    report_pub = session.declare_publisher(
        keys.report(robot), congestion_control=block, express=True
    )
    return subscribers, best_pub, report_pub


def _steps(
    scenario: Scenario,
    robot: int,
    mailbox: Mailbox,
    best_pub: FaultyPublisher,
    report_pub: zenoh.Publisher,
) -> None:
    """Steps as the world's states come: the roster says whether to compute one; a state of a
    later step mid-step means the world went on without this robot (it joins the newest)."""
    previous = np.zeros((1, scenario.mpc.horizon_steps, 2))
    previous_step = -1
    rngs = [robot_rng(scenario.run.seed, robot)]
    options = mailbox.options
    clock = GenerationClock() if options.mode == "realtime" else None
    while True:
        own = mailbox.begin_step()
        k = own.k
        if k >= scenario.step_count:  # the states at t_K: the world has applied the last step
            if previous_step != scenario.step_count - 1:  # a forged end, or this agent fell out
                raise RunFailedError(
                    f"the run ended (states of step {k}) while this robot's last step was "
                    f"{previous_step}, not {scenario.step_count - 1}"
                )
            return
        if own.roster is not None and not own.roster[robot]:
            mailbox.next_step()  # not (yet) waited for: rejoin at a later step
            continue
        mailbox.in_step = True
        if previous_step >= 0 and k - previous_step > 1:  # missed steps: the world ran the tail
            previous = aged_plan(previous, k - previous_step - 1)
        try:
            search, timing = _search(scenario, robot, k, mailbox, best_pub, previous, rngs, clock)
        except ResyncError:
            log.warning("step %d abandoned: the world is at a later step", k)
            continue
        previous = _report_step(k, robot, search, timing, mailbox, best_pub, report_pub, clock)
        previous_step = k
        mailbox.next_step()


def _search(
    scenario: Scenario,
    robot: int,
    k: int,
    mailbox: Mailbox,
    best_pub: FaultyPublisher,
    previous: np.ndarray,
    rngs: list[np.random.Generator],
    clock: GenerationClock | None,
) -> tuple[StepSolver, StepTiming]:
    """Step k's search, run in rounds with the neighbours until done or (real time) the stop."""
    states = mailbox.wait_states((robot, *scenario.neighbors[robot]))
    problem = step_problem(scenario, k, states, (robot,))
    encode = mailbox.wire.encode  # encode_best's bytes, the step's fixed ones built once

    def publish(number: int, plan: np.ndarray) -> None:
        best_pub.put(encode(k, number, robot, plan))

    timing = StepTiming()
    if mailbox.trace is not None:
        publish, exchange = _traced_round(mailbox.trace, k, robot, best_pub, mailbox)
    else:
        exchange = mailbox.exchange(publish)
    stop_early = None
    if clock is not None:
        clock.begin(mailbox.deadline, tick=mailbox.deadline + mailbox.options.margin_s)
        exchange, stop_early = clock.timed(exchange), clock
    search = start_step(scenario, problem, previous, rngs, exchange, timing=timing)
    search.run(stop_early)  # one search, which may go on after the report
    return search, timing


def _traced_round(
    trace: RoundTrace, k: int, robot: int, best_pub: FaultyPublisher, mailbox: Mailbox
) -> tuple[Callable[[int, np.ndarray], None], Exchange]:
    """The publish and the exchange of step k, timed into `trace` (the same calls)."""
    clock = time.perf_counter
    times = [0.0, 0.0, 0.0]
    encode = mailbox.wire.encode

    def publish(number: int, plan: np.ndarray) -> None:
        times[0] = clock()
        trace.begin()
        payload = encode(k, number, robot, plan)
        times[1] = clock()
        best_pub.put(payload)
        times[2] = clock()

    exchange = mailbox.exchange(publish)

    def traced_exchange(number: int, plans: np.ndarray) -> np.ndarray:
        out = exchange(number, plans)
        trace.round(k, number, *times)
        return out

    return publish, traced_exchange


def _report_step(
    k: int,
    robot: int,
    search: StepSolver,
    timing: StepTiming,
    mailbox: Mailbox,
    best_pub: FaultyPublisher,
    report_pub: zenoh.Publisher,
    clock: GenerationClock | None,
) -> np.ndarray:
    """Send step k's report; in real time go on refining while the tick is ahead and send a
    final one. The plan the next step opens from: the refined one if it was in time."""
    result = search.result()
    options = mailbox.options
    # Met: the report leaves before the world's tick (the deadline is margin_s ahead of it).
    met = mailbox.deadline is None or time.perf_counter() <= mailbox.deadline + options.margin_s
    go_on = clock is not None and options.refine and not search.complete and clock.can_refine()
    report = _report(k, robot, result, timing, mailbox, best_pub, deadline_met=met, final=not go_on)
    report_pub.put(encode_report(report))
    if clock is not None:
        clock.reported()
    if not go_on:
        return result.plan
    refined = _refine(search, clock, mailbox)
    if refined is None:
        return result.plan
    report = _report(k, robot, refined, timing, mailbox, best_pub, deadline_met=met)
    report_pub.put(encode_report(report))
    return refined.plan if time.perf_counter() < clock.tick else result.plan


def _refine(search: StepSolver, clock: GenerationClock, mailbox: Mailbox) -> StepResult | None:
    """Go on with a step already reported until its generations are done or the tick is too
    near: the refined answer, or None if the world's next step came first.

    At the agent's own priority: a starved thread that holds the GIL would also hold up the
    agent's callbacks (docs/decisions.md, "Refinement after the report")."""
    mailbox.refining = True
    clock.resume()
    try:
        search.run(clock.stop_refining)
    except ResyncError:
        return None
    finally:
        mailbox.refining = False
    return search.result()


def warm_up(scenario: Scenario, robot: int) -> None:
    """Load the compiled kernels and the optimiser's libraries before the run starts: one
    throwaway step (CCPSO: two generations; SQP and the exact responses: one exchange), its
    own random stream (the robot's is untouched). Unwarmed, the first real-time steps of an
    SQP agent missed their deadlines for over a second."""
    short = dataclasses.replace(
        scenario,
        ccpso=dataclasses.replace(scenario.ccpso, generations=2),
        mpc=dataclasses.replace(scenario.mpc, sqp_exchanges=1),
    )
    problem = step_problem(short, 0, np.array(short.initial), (robot,))
    width = short.neighbor_table()[0].shape[1]
    horizon = short.mpc.horizon_steps

    def no_neighbours(number: int, plans: np.ndarray) -> np.ndarray:
        return np.zeros((1, width, horizon, 2))

    rng = [np.random.default_rng(0)]
    # Loading the kernels makes numba probe for a BLAS by importing scipy.linalg (0.16 CPU-s
    # and 12 MiB of every agent, an OpenBLAS thread). No kernel calls BLAS or LAPACK, so a
    # CCPSO agent's probe is told there is none; SLSQP needs SciPy's linear algebra itself
    # (docs/decisions.md, "Agents start without SciPy's linear algebra").
    probe = "scipy.linalg.cython_blas"
    blocked = probe not in sys.modules and short.mpc.optimizer == "ccpso"
    if blocked:
        sys.modules[probe] = None  # type: ignore[assignment]
    try:
        solve_step(short, problem, np.zeros((1, horizon, 2)), rng, no_neighbours)
    finally:
        if blocked:
            del sys.modules[probe]


def _report(
    k: int,
    robot: int,
    result: StepResult,
    timing: StepTiming,
    mailbox: Mailbox,
    best_pub: FaultyPublisher,
    *,
    deadline_met: bool,
    final: bool = True,
) -> StepReport:
    return report_from_result(
        result,
        0,
        k=k,
        robot=robot,
        compute_s=timing.compute_s,
        deadline_met=deadline_met,
        stale_bests=mailbox.stale,
        dropped_messages=mailbox.drops.total,
        injected_drops=best_pub.drops,
        injected_delays=best_pub.delays,
        final=final,
    )
