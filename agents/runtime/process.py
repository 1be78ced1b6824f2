"""The agent process: one robot's controller, in synchronous rounds with its neighbours.

It needs only the run's endpoint, run id and robot index: it waits for the world's liveliness
token, fetches the resolved scenario from the world's queryable, subscribes to its own state,
its neighbours' states and their bests (nothing else), and declares `alive`; once it sees its
neighbours' `alive` tokens (so they hold its subscriptions and it holds theirs) it declares
`ready`. Each step it waits for the states at t_k, runs the controller with an exchange that
publishes its plan of number l and waits for its neighbours' plans of the same number, and sends
its report (input and record fields) to the world. In realtime, from its second step, an agent
that stopped short of L generations goes on refining after that report and sends a final one
(see `_refine`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from agents.mpc.ccpso import StepResult
from agents.mpc.problem import step_problem
from agents.mpc.solver import (
    Exchange,
    StepSolver,
    StepTiming,
    robot_rng,
    solve_step,
    start_step,
)
from world.model.plant import aged_plan
from world.model.scenario import Scenario
from world.model.steps import StepReport, report_from_result
from world.runtime.session import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_STOPPED,
    Event,
    Inbox,
    Presence,
    RunFailedError,
    StopFlag,
    StopRequestedError,
    closing,
    freeze_heap,
    open_session,
)
from world.runtime.wire import (
    DropCounter,
    KeySpace,
    Limits,
    StateMessage,
    WireError,
    decode_best,
    decode_scenario,
    decode_state,
    encode_best,
    encode_report,
)

log = logging.getLogger("agent")

# Realtime: the report must be at the world before its tick; this covers finishing the step,
# encoding and sending the report, and scheduling noise on a loaded machine.
DEFAULT_MARGIN_S = 0.03
# A round waits this long for a neighbour's best (realtime, or lockstep with faults).
DEFAULT_ROUND_BUDGET_S = 0.01
# Realtime: a round goes on without waiting while each neighbour's newest best of the step is
# at most this many generations older than the round's (bounded staleness). Exact rounds make
# each of the 10 agents on two cores sleep and wake once per generation, on a cold cache:
# 43.6-72.5 generations per step against 71.3-93.1 with 3 (four interleaved pairs of `python
# -m scripts.launch --mode realtime --robots 10 --duration 10`), E_T and e(t_f) alike; lags of
# 6 and 12 did no better (README, Decisions).
DEFAULT_MAX_LAG = 3
GENERATION_SAFETY = 1.5
# Realtime refinement (after the report at the safe stop): the final report should be at the
# world by its tick; one that is not is ignored (the first one was applied).
REFINE_MARGIN_S = 0.005
FINISH_WINDOW = 5  # steps over which the time to finish a step is remembered
REJOIN_WAIT_S = 1.0
# Agents run below the world and the router (nice 0), which keep the clock and carry the
# messages: with 50 agents on 2 cores at nice 0, 52 % of deadlines were met, the world's
# ticks up to 14.5 ms late; at +5, 99.9 %, 1.3 ms (`python -m scripts.bench_realtime
# --search-max 0 --counts 50`). And as SCHED_BATCH (Linux): a woken agent does not preempt
# the one computing, so each finishes its generation on a warm cache (10 agents: 82.4-88.2
# generations against 75.7-82.9, three interleaved runs of `--counts 10`).
AGENT_NICENESS = 5
FAULT_STREAM = 0xFA17  # spawn key of the fault-injection stream, beside the robot's own


class RobotIndexError(Exception):
    """The robot index is not one of the run's robots."""


class ResyncError(Exception):
    """This robot's state for a later step arrived mid-step (it froze, or overran its
    deadline, and the world went on): abandon the step and join the newest one."""


@dataclass(frozen=True)
class AgentOptions:
    """How an agent keeps time.

    mode: "lockstep" (full L generations, rounds wait for every live roster neighbour) or
    "realtime" (stop before deadline = the step's tick + dt - margin_s);
    round_budget_s: the longest a round waits for a neighbour's best before it uses the
    latest it has (None: wait while the neighbour is alive; lockstep without faults only);
    max_lag: realtime, a round of number l waits only for neighbours whose newest best of the
    step is older than l - max_lag, and uses each one's newest (None: DEFAULT_MAX_LAG in
    realtime; lockstep rounds always wait for number l itself, so runs are reproducible);
    world_grace_s: how long the world's token may be gone (a link lost and coming back)
    before this agent gives up; rejoin: a restarted agent, whose neighbours may be dead;
    refine: realtime CCPSO, after the report at the safe stop go on with the step's
    generations while the tick is ahead, without waiting in rounds, and send a final report
    that replaces the first if it is in by the tick.
    """

    mode: str = "lockstep"
    margin_s: float = DEFAULT_MARGIN_S
    round_budget_s: float | None = None
    max_lag: int | None = None
    world_grace_s: float = 3.0
    rejoin: bool = False
    refine: bool = True


class Mailbox:
    """What robot j has received: the states of its current step (and later ones), its
    neighbours' bests of the current step by number, and each neighbour's newest best (of this
    step or an earlier one)."""

    def __init__(
        self,
        *,
        robot: int,
        scenario: Scenario,
        keys: KeySpace,
        inbox: Inbox,
        presence: Presence,
        drops: DropCounter,
        stop: StopFlag,
        options: AgentOptions | None = None,
    ) -> None:
        self.robot = robot
        self.neighbors = scenario.neighbors[robot]
        self.keys = keys
        self.limits = Limits.of(scenario)
        self.inbox = inbox
        self.presence = presence
        self.drops = drops
        self.stop = stop
        self.options = options or AgentOptions()
        self.nbr_index, self.nbr_weight = scenario.neighbor_table()
        self.dt_s = scenario.run.dt_s
        self.any_number = range(0, self.limits.generations + 1)
        self.step = 0
        self.number = 0
        self.in_step = False  # between the step's states and its report
        self.state_msgs: dict[int, dict[int, StateMessage]] = {}
        self.arrival: dict[int, float] = {}  # step -> when this robot's own state came
        self.newest_own_step = -1  # of this robot's states received: one later than step resyncs
        self.known_states: dict[int, np.ndarray] = {}
        self.roster: np.ndarray | None = None
        self._participants: list[int] | None = None  # cached until the roster or presence changes
        self.bests: dict[tuple[int, int], np.ndarray] = {}
        self.newest: dict[int, tuple[int, int, np.ndarray]] = {}  # i -> (k, l, plan), k <= step
        self.next_bests: list[tuple[int, int, np.ndarray]] = []  # (l, i, plan) of step + 1
        self.stale = 0  # neighbour bests used older than a round asked for, this step
        self.refining = False  # after the step's first report: rounds do not wait
        self.deadline: float | None = None
        self.world_gone_at: float | None = None

    @property
    def open_window(self) -> bool:
        """Any exchange number of the step is accepted (rounds that may time out)."""
        return self.options.round_budget_s is not None or self.options.mode == "realtime"

    def wait_for(self, done: Callable[[], bool], until: float | None = None) -> bool:
        """Handle events until done() (True) or `until` passes (False)."""
        while not done():
            if self.in_step and self.newest_own_step > self.step:
                raise ResyncError
            if self.world_gone_at is not None:
                gone_s = time.perf_counter() - self.world_gone_at
                if gone_s > self.options.world_grace_s:
                    raise RunFailedError(f"the world left the run during step {self.step}")
            wake = until
            if self.world_gone_at is not None:
                grace_end = self.world_gone_at + self.options.world_grace_s + 0.01
                wake = grace_end if wake is None else min(wake, grace_end)
            event = self.inbox.get(self.stop, wake)
            if event is not None:
                self.handle(event)
            elif until is not None and time.perf_counter() >= until:
                return done()
        return True

    def begin_step(self) -> StateMessage:
        """Wait for this robot's state of the current step or a later one (the newest wins:
        a robot that fell behind joins the world's present step)."""
        self.wait_for(lambda: any(self.robot in got for got in self.state_msgs.values()))
        k = max(k for k, got in self.state_msgs.items() if self.robot in got)
        for old in [s for s in self.state_msgs if s < k]:
            del self.state_msgs[old]
        if k != self.step:
            self.step = k
            self.bests = {}
        own = self.state_msgs[k][self.robot]
        self.roster = own.roster
        self._participants = None
        self.deadline = None
        if self.options.mode == "realtime":
            dt_s = self.dt_s
            tick = self.arrival.get(k, time.perf_counter()) - own.since_tick_s
            self.deadline = tick + dt_s - self.options.margin_s
        return own

    def wait_states(self, robots: tuple[int, ...]) -> np.ndarray:
        """(M, 3) true states at t_k: the rows of `robots` known, the others NaN. Realtime: a
        neighbour's state not in within a round budget is its last known one."""
        got = self.state_msgs.setdefault(self.step, {})
        until = None
        if self.options.mode == "realtime":
            until = time.perf_counter() + (self.options.round_budget_s or 0.0)
        self.wait_for(lambda: all(j in got for j in robots), until)
        states = np.full((self.limits.robots, 3), np.nan)
        for j in robots:
            if j in got:
                states[j] = got[j].state
            elif j in self.known_states:
                states[j] = self.known_states[j]
            else:  # never heard of: wait, it comes with every step
                self.wait_for(lambda j=j: j in got)
                states[j] = got[j].state
        return states

    def participants(self) -> list[int]:
        """The neighbours whose bests this step's rounds wait for."""
        if self._participants is None:
            self._participants = [
                i
                for i in self.neighbors
                if (self.roster is None or self.roster[i]) and i in self.presence.alive
            ]
        return self._participants

    def exchange(self, publish: Callable[[int, np.ndarray], None]) -> Exchange:
        """The controller's exchange for this robot alone (batch B = 1)."""
        nbr_index, nbr_weight = self.nbr_index[self.robot], self.nbr_weight[self.robot]
        width = len(nbr_index)
        budget_s = self.options.round_budget_s
        max_lag = self.options.max_lag
        newest_number = self.step_newest_number

        def exchange(number: int, plans: np.ndarray) -> np.ndarray:
            self.number = number
            publish(number, plans[0])
            until = None
            if budget_s is not None:
                until = time.perf_counter() + budget_s
            if self.deadline is not None:
                until = self.deadline if until is None else min(until, self.deadline)
            if self.refining:  # the step's rounds are over: take what has come
                until = time.perf_counter()
            if max_lag is None:
                self.wait_for(
                    lambda: all((number, i) in self.bests for i in self.participants()), until
                )
                plan_of, wanted = self._plan_of, number
            else:
                wanted = max(0, number - max_lag)
                self.drain()
                self.wait_for(
                    lambda: all(newest_number(i) >= wanted for i in self.participants()), until
                )
                plan_of = self._newest_plan_of
            out = np.zeros((1, width, *plans.shape[1:]))
            for slot in range(width):
                if nbr_weight[slot] > 0:  # padding slots stay zero
                    out[0, slot] = plan_of(int(nbr_index[slot]), wanted)
            self.number = number + 1
            return out

        return exchange

    def step_newest_number(self, i: int) -> int:
        """The number of neighbour i's newest best of this step; -1 before its first."""
        got = self.newest.get(i)
        return got[1] if got is not None and got[0] == self.step else -1

    def _plan_of(self, i: int, number: int) -> np.ndarray:
        """Neighbour i's plan of `number`, or else the newest it has (stale)."""
        plan = self.bests.pop((number, i), None)
        if plan is not None:
            return plan
        self.stale += 1
        return self._newest_known(i)

    def _newest_plan_of(self, i: int, wanted: int) -> np.ndarray:
        """Neighbour i's newest plan of this step (stale when its number is below `wanted`), or
        else the newest it has."""
        got = self.newest.get(i)
        if got is not None and got[0] == self.step and got[1] >= wanted:
            return got[2]
        self.stale += 1
        return self._newest_known(i)

    def _newest_known(self, i: int) -> np.ndarray:
        """Neighbour i's newest plan: of this step, or the tail of an earlier step's, shifted
        as the world shifts a silent robot's plan (zeros when it never sent one)."""
        newest = self.newest.get(i)
        if newest is None:
            return np.zeros((self.limits.horizon_steps, 2))
        k, _, plan = newest
        return aged_plan(plan, self.step - k)

    def next_step(self) -> None:
        self.state_msgs.pop(self.step, None)
        self.arrival.pop(self.step, None)
        self.step += 1
        self.number = 0
        self.stale = 0
        self.in_step = False
        self.bests = {}
        for number, i, plan in self.next_bests:
            self.bests[(number, i)] = plan
            self._note_newest(i, number, plan)
        self.next_bests = []

    def _note_newest(self, i: int, number: int, plan: np.ndarray) -> None:
        """Neighbour i's best of this step, number `number`: its newest if it is the latest."""
        got = self.newest.get(i)
        if got is None or got[0] < self.step or number > got[1]:
            self.newest[i] = (self.step, number, plan)

    def drain(self) -> None:
        """Handle every event already queued, but of several bests from one neighbour decode
        only the last (the newest: each sender's bests come in order), or, when that is of the
        next step or is dropped, the last before it that is of this step. A lagging round uses
        each neighbour's newest best, so the others would be decoded for nothing."""
        queued: dict[int, list[Event]] = {}
        while (event := self.inbox.poll()) is not None:
            kind, tag, _ = event
            if kind == "data" and tag[0] == "best":
                queued.setdefault(tag[1], []).append(event)
            else:
                self.handle(event)
        for events in queued.values():
            for event in reversed(events):
                if self.handle(event):
                    break

    def handle(self, event: Event) -> bool:
        """Apply one event; True when it was a best of this step, taken."""
        kind, tag, value = event
        if kind == "presence":
            left = self.presence.update(tag, value)
            self._participants = None
            if left == "world":
                self.world_gone_at = time.perf_counter()
            elif self.presence.world:
                self.world_gone_at = None
            if left is not None and left != "world":
                log.info("%s left the run during step %d", left, self.step)
            return False
        received_s = None
        if kind == "timed":
            value, received_s = value
        what, sender = tag
        try:
            if what == "state":
                msg = decode_state(
                    value, robot=sender, limits=self.limits, step=self.step, later=True
                )
                got = self.state_msgs.setdefault(msg.k, {})
                if sender in got:
                    raise WireError(f"a second state for step {msg.k}")
                got[sender] = msg
                self.known_states[sender] = msg.state
                if sender == self.robot:  # the deadline counts from when the state came
                    self.arrival[msg.k] = time.perf_counter() if received_s is None else received_s
                    self.newest_own_step = max(self.newest_own_step, msg.k)
            else:
                window = self.open_window
                numbers = self.any_number if window else range(self.number, self.number + 2)
                best = decode_best(
                    value,
                    robot=sender,
                    limits=self.limits,
                    step=self.step,
                    numbers=numbers,
                    ahead=1 if window else 0,
                )
                if best.k > self.step:
                    self.next_bests.append((best.number, sender, best.plan))
                    return False
                if (best.number, sender) in self.bests:
                    raise WireError(f"a second best of number {best.number}")
                self._note_newest(sender, best.number, best.plan)
                if best.number >= self.number:
                    self.bests[(best.number, sender)] = best.plan
                return True
        except WireError as exc:  # a stale one was sent before its sender knew the step ended
            key = self.keys.state(sender) if what == "state" else self.keys.best(sender)
            self.drops.drop(key, exc)
        return False


def fetch_scenario(
    session: zenoh.Session, keys: KeySpace, drops: DropCounter, stop: StopFlag, deadline: float
) -> Scenario:
    """The resolved scenario from the world's queryable (whose token is already seen)."""
    while time.perf_counter() < deadline:
        stop.check()
        for reply in session.get(keys.scenario(), timeout=1.0):
            if reply.ok is None:
                continue
            try:
                return decode_scenario(reply.ok.payload, run_id=keys.run_id)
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
    options: AgentOptions | None = None,
) -> int:
    """Run robot `robot` of the run until its end or a signal; the exit code."""
    lower_priority()  # before Zenoh's threads start: they inherit it
    try:
        session = open_session(config, one_zenoh_thread=True)
    except zenoh.ZError as exc:
        log.error("cannot open a Zenoh session: %s", str(exc).split(" at ")[0])
        return EXIT_FAILED
    try:
        with closing(session, log):
            _run(session, keys, robot, startup_timeout_s, stop, options or AgentOptions())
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
    """This process below the world and the router: AGENT_NICENESS, and SCHED_BATCH where
    the system has it (neither needs a privilege)."""
    try:
        os.nice(AGENT_NICENESS)
        if hasattr(os, "SCHED_BATCH"):
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except OSError as exc:
        log.warning("cannot lower this agent's priority: %s", exc)


class FaultyPublisher:
    """Publishes this robot's bests, dropping or delaying a seeded fraction of them (the
    scenario's [faults]); the counts go into every report."""

    def __init__(self, publisher: zenoh.Publisher, scenario: Scenario, robot: int) -> None:
        self.publisher = publisher
        self.faults = scenario.faults
        self.active = self.faults.drop_best_fraction + self.faults.delay_best_fraction > 0
        # Its own stream: the robot's optimiser stream is the same with or without faults.
        self.rng = np.random.default_rng(
            np.random.SeedSequence(scenario.run.seed, spawn_key=(robot, FAULT_STREAM))
        )
        self.drops = 0
        self.delays = 0
        self.timers: list[threading.Timer] = []

    def put(self, payload: bytes) -> None:
        if self.active:
            draw = self.rng.random()
            if draw < self.faults.drop_best_fraction:
                self.drops += 1
                return
            if draw < self.faults.drop_best_fraction + self.faults.delay_best_fraction:
                self.delays += 1
                timer = threading.Timer(self.faults.delay_s, self._late_put, (payload,))
                timer.daemon = True
                timer.start()
                self.timers = [t for t in self.timers if t.is_alive()] + [timer]
                return
        self.publisher.put(payload)

    def _late_put(self, payload: bytes) -> None:
        with contextlib.suppress(zenoh.ZError):
            self.publisher.put(payload)

    def close(self) -> None:
        for timer in self.timers:
            timer.cancel()


def _run(
    session: zenoh.Session,
    keys: KeySpace,
    robot: int,
    startup_timeout_s: float,
    stop: StopFlag,
    options: AgentOptions,
) -> None:
    inbox, presence, drops = Inbox(), Presence(keys), DropCounter(log)
    deadline = time.perf_counter() + startup_timeout_s
    watch = session.liveliness().declare_subscriber(
        keys.presence(), inbox.on_presence, history=True
    )
    while not presence.world:
        event = inbox.get(stop, deadline)
        if event is None:
            raise RunFailedError(f"no world for run {keys.run_id!r} after {startup_timeout_s:g} s")
        presence.update(event[1], event[2])
    scenario = fetch_scenario(session, keys, drops, stop, deadline)
    if not 0 <= robot < scenario.robot_count:
        last = scenario.robot_count - 1
        raise RobotIndexError(f"--robot: run {keys.run_id!r} has robots 0..{last}, got {robot}")
    if options.round_budget_s is None and (
        options.mode == "realtime"
        or scenario.faults.drop_best_fraction + scenario.faults.delay_best_fraction > 0
    ):
        options = dataclasses.replace(options, round_budget_s=DEFAULT_ROUND_BUDGET_S)
    if options.max_lag is None and options.mode == "realtime":
        options = dataclasses.replace(options, max_lag=DEFAULT_MAX_LAG)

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
    neighbors = scenario.neighbors[robot]
    known = (robot, *neighbors)
    subscribers = [
        session.declare_subscriber(
            keys.state(j),
            (inbox.on_timed_sample if j == robot else inbox.on_sample)(("state", j)),
        )
        for j in known
    ] + [session.declare_subscriber(keys.best(i), inbox.on_sample(("best", i))) for i in neighbors]
    block = zenoh.CongestionControl.BLOCK
    # Realtime rounds take bests up to max_lag generations old, so a best may wait for Zenoh's
    # batching (up to transport/link/tx/queue/batching/time_limit, 1 ms) rather than wake the Zenoh
    # thread for every put. Lockstep rounds wait for each best: there it is sent at once.
    express = options.mode != "realtime"
    best_pub = FaultyPublisher(
        session.declare_publisher(keys.best(robot), congestion_control=block, express=express),
        scenario,
        robot,
    )
    report_pub = session.declare_publisher(
        keys.report(robot), congestion_control=block, express=True
    )
    alive = session.liveliness().declare_token(keys.alive_robot(robot))
    # A restarted robot's neighbours may be dead: it waits for them only briefly.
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
        best_pub.close()
        if drops.bad:  # stale ones are expected: in realtime every step ends with some
            log.warning("%s", drops.summary())
        for entity in (ready, alive, best_pub.publisher, report_pub, *subscribers, watch):
            entity.undeclare()


def _steps(
    scenario: Scenario,
    robot: int,
    mailbox: Mailbox,
    best_pub: FaultyPublisher,
    report_pub: zenoh.Publisher,
) -> None:
    """Steps as the world's states come: the roster says whether to compute one; a state of a
    later step mid-step means the world went on without this robot (it joins the newest)."""
    known = (robot, *scenario.neighbors[robot])
    horizon = scenario.mpc.horizon_steps
    previous = np.zeros((1, horizon, 2))
    previous_step = -1
    rngs = [robot_rng(scenario.run.seed, robot)]
    options = mailbox.options
    clock = GenerationClock() if options.mode == "realtime" else None
    refine = clock is not None and options.refine
    while True:
        own = mailbox.begin_step()
        k = own.k
        if k >= scenario.step_count:
            return  # the states at t_K: the world has applied the last step
        if own.roster is not None and not own.roster[robot]:
            mailbox.next_step()  # not (yet) waited for: rejoin at a later step
            continue
        mailbox.in_step = True
        if previous_step >= 0 and k - previous_step > 1:  # missed steps: the world ran the tail
            previous = aged_plan(previous, k - previous_step - 1)
        try:
            states = mailbox.wait_states(known)
            problem = step_problem(scenario, k, states, (robot,))

            def publish(number: int, plan: np.ndarray, k: int = k) -> None:
                best_pub.put(encode_best(k, number, robot, plan))

            timing = StepTiming()
            exchange = mailbox.exchange(publish)
            stop_early = None
            if clock is not None:
                clock.begin(mailbox.deadline, tick=mailbox.deadline + options.margin_s)
                exchange, stop_early = clock.timed(exchange), clock.stop_early
            search = start_step(scenario, problem, previous, rngs, exchange, timing=timing)
            search.run(stop_early)  # one search, which may go on after the report
            result = search.result()
        except ResyncError:
            log.warning("step %d abandoned: the world is at a later step", k)
            continue
        previous, previous_step = result.plan, k
        # Met: the report leaves before the world's tick (the deadline is margin_s ahead of it).
        met = mailbox.deadline is None or time.perf_counter() <= mailbox.deadline + options.margin_s
        go_on = refine and not search.complete and clock.can_refine()
        report = _report(
            k, robot, result, timing, mailbox, best_pub, deadline_met=met, final=not go_on
        )
        report_pub.put(encode_report(report))
        if clock is not None:
            clock.reported()
        if go_on:
            refined = _refine(search, clock, mailbox)
            if refined is not None:
                report = _report(k, robot, refined, timing, mailbox, best_pub, deadline_met=met)
                report_pub.put(encode_report(report))
                if time.perf_counter() < clock.tick:  # else the world applies the first one
                    previous = refined.plan
        mailbox.next_step()


def _refine(search: StepSolver, clock: GenerationClock, mailbox: Mailbox) -> StepResult | None:
    """Go on with a step already reported until its generations are done or the tick is too
    near: the refined answer, or None if the world's next step came first.

    At the agent's own priority. With the main thread at SCHED_IDLE for this phase, four
    50-robot runs lost 3, 5, 11 and 1 inputs, two at the same priority none (and reached more
    generations): a starved thread that holds the GIL also holds up the agent's callbacks
    (README, Decisions)."""
    mailbox.refining = True
    clock.resume()
    try:
        search.run(clock.stop_refining)
    except ResyncError:
        return None
    finally:
        mailbox.refining = False
    return search.result()


class GenerationClock:
    """The anytime stop: no generation starts that would not end, and leave time to finish the
    step, before the deadline. A generation's cost is the slowest of the step so far, with a
    safety factor; finishing (the final evaluation, encoding and sending the report) is the
    slowest of the last steps' finishes, which on a crowded machine is several milliseconds."""

    def __init__(self, finish_s: float = 0.0) -> None:
        self.deadline: float | None = None
        self.tick: float | None = None
        self.finish_s = finish_s
        self._finishes: list[float] = []
        self.last = 0.0
        self.slowest_s = 0.0
        self.stopped_at: float | None = None

    def begin(self, deadline: float | None, *, tick: float | None = None) -> None:
        """A step begins: its deadline, and the world's tick that ends it."""
        self.deadline = deadline
        self.tick = tick
        self.last = time.perf_counter()
        self.slowest_s = 0.0
        self.stopped_at = None

    def timed(self, exchange: Exchange) -> Exchange:
        def timed_exchange(number: int, plans: np.ndarray) -> np.ndarray:
            out = exchange(number, plans)
            now = time.perf_counter()
            if number > 0:
                self.slowest_s = max(self.slowest_s, now - self.last)
            self.last = now
            return out

        return timed_exchange

    def stop_early(self, generation: int) -> bool:
        if self.deadline is None:
            return False
        now = time.perf_counter()
        if now + GENERATION_SAFETY * self.slowest_s + self.finish_s > self.deadline:
            self.stopped_at = now
            return True
        return False

    def can_refine(self) -> bool:
        """Time for one more generation, and a final report, before the tick, in a step after
        the agent's first. In its first step no finish has been timed yet, for it or for the
        others, and the world's states go out one by one. 50-robot runs that refined there too
        lost inputs at step 0 in 2 of 27 runs (2 and 16 of them), 8 runs without none
        (README, Decisions)."""
        return bool(self._finishes) and not self.stop_refining(0)

    def resume(self) -> None:
        """Refinement begins: the first generation's time counts from now, not from the stop."""
        self.last = time.perf_counter()

    def stop_refining(self, generation: int) -> bool:
        if self.tick is None:
            return True
        spare_s = GENERATION_SAFETY * self.slowest_s + self.finish_s + REFINE_MARGIN_S
        return time.perf_counter() + spare_s > self.tick

    def reported(self) -> None:
        """The step's report is sent: learn how long finishing took (last FINISH_WINDOW)."""
        started = self.stopped_at if self.stopped_at is not None else self.last
        self._finishes = [*self._finishes[-(FINISH_WINDOW - 1) :], time.perf_counter() - started]
        self.finish_s = max(self._finishes)


def warm_up(scenario: Scenario, robot: int) -> None:
    """Load the compiled kernels before the run starts: one throwaway step of two generations
    (its own random stream; the robot's stream is untouched)."""
    if scenario.mpc.optimizer != "ccpso":
        return
    short = dataclasses.replace(scenario, ccpso=dataclasses.replace(scenario.ccpso, generations=2))
    problem = step_problem(short, 0, np.array(short.initial), (robot,))
    width = short.neighbor_table()[0].shape[1]
    horizon = short.mpc.horizon_steps

    def no_neighbours(number: int, plans: np.ndarray) -> np.ndarray:
        return np.zeros((1, width, horizon, 2))

    rng = [np.random.default_rng(0)]
    solve_step(short, problem, np.zeros((1, horizon, 2)), rng, no_neighbours)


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
