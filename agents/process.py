"""The agent process: one robot's controller, in synchronous rounds with its neighbours.

It needs only the run's endpoint, run id and robot index: it waits for the world's liveliness
token, fetches the resolved scenario from the world's queryable, subscribes to its own state,
its neighbours' states and their bests (nothing else), and declares `alive`; once it sees its
neighbours' `alive` tokens (so they hold its subscriptions and it holds theirs) it declares
`ready`. Each step it waits for the states at t_k, runs the controller with an exchange that
publishes its plan of number l and waits for its neighbours' plans of the same number, and sends
its report (input and record fields) to the world.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

import numpy as np
import zenoh

from agents.ccpso import StepResult
from agents.controller import Exchange, StepTiming, robot_rng, solve_step
from agents.problem import StepProblem, step_problem
from world.runtime import (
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
    open_session,
)
from world.scenario import Scenario
from world.wire import (
    DropCounter,
    KeySpace,
    Limits,
    StepReport,
    WireError,
    decode_best,
    decode_scenario,
    decode_state,
    encode_best,
    encode_report,
)

log = logging.getLogger("agent")


class RobotIndexError(Exception):
    """The robot index is not one of the run's robots."""


class Mailbox:
    """What robot j has received for its current window: step k's states and the neighbours'
    plans of exchange numbers l and l + 1 (a neighbour can be one number ahead, never more:
    its number l + 1 needs this robot's l)."""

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
    ) -> None:
        self.robot = robot
        self.neighbors = scenario.neighbors[robot]
        self.keys = keys
        self.limits = Limits.of(scenario)
        self.inbox = inbox
        self.presence = presence
        self.drops = drops
        self.stop = stop
        self.nbr_index, self.nbr_weight = scenario.neighbor_table()
        self.step = 0
        self.number = 0
        self.finishing = False  # past the last step: neighbours may leave
        self.states: dict[int, np.ndarray] = {}
        self.bests: dict[tuple[int, int], np.ndarray] = {}

    def wait_for(self, done: Callable[[], bool]) -> None:
        while not done():
            event = self.inbox.get(self.stop)
            if event is not None:
                self.handle(event)

    def wait_states(self, robots: tuple[int, ...]) -> np.ndarray:
        """(M, 3) true states at t_k: the rows of `robots` known, the others NaN."""
        self.wait_for(lambda: all(j in self.states for j in robots))
        states = np.full((self.limits.robots, 3), np.nan)
        for j in robots:
            states[j] = self.states[j]
        return states

    def exchange(self, publish: Callable[[int, np.ndarray], None]) -> Exchange:
        """The controller's exchange for this robot alone (batch B = 1)."""
        nbr_index, nbr_weight = self.nbr_index[self.robot], self.nbr_weight[self.robot]
        width = len(nbr_index)

        def exchange(number: int, plans: np.ndarray) -> np.ndarray:
            self.number = number
            publish(number, plans[0])
            self.wait_for(lambda: all((number, i) in self.bests for i in self.neighbors))
            out = np.zeros((1, width, *plans.shape[1:]))
            for slot in range(width):
                if nbr_weight[slot] > 0:  # padding slots stay zero
                    out[0, slot] = self.bests.pop((number, int(nbr_index[slot])))
            self.number = number + 1
            return out

        return exchange

    def next_step(self) -> None:
        self.step += 1
        self.number = 0
        self.states.clear()
        self.bests.clear()

    def handle(self, event: Event) -> None:
        kind, tag, value = event
        if kind == "presence":
            left = self.presence.update(tag, value)
            neighbour = left in {f"robot {i}" for i in self.neighbors}
            if left == "world" or (neighbour and not self.finishing):
                raise RunFailedError(f"{left} left the run during step {self.step}")
            return
        what, sender = tag
        key = self.keys.state(sender) if what == "state" else self.keys.best(sender)
        try:
            if what == "state":
                msg = decode_state(value, robot=sender, limits=self.limits, step=self.step)
                if sender in self.states:
                    raise WireError(f"a second state for step {self.step}")
                self.states[sender] = msg.state
            else:
                numbers = range(self.number, self.number + 2)
                best = decode_best(
                    value, robot=sender, limits=self.limits, step=self.step, numbers=numbers
                )
                if (best.number, sender) in self.bests:
                    raise WireError(f"a second best of number {best.number}")
                self.bests[(best.number, sender)] = best.plan
        except WireError as exc:
            self.drops.drop(key, exc)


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
    keys: KeySpace, robot: int, config: zenoh.Config, *, startup_timeout_s: float, stop: StopFlag
) -> int:
    """Run robot `robot` of the run until its end or a signal; the exit code."""
    try:
        session = open_session(config)
    except zenoh.ZError as exc:
        log.error("cannot open a Zenoh session: %s", str(exc).split(" at ")[0])
        return EXIT_FAILED
    try:
        with session:
            _run(session, keys, robot, startup_timeout_s, stop)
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


def _run(
    session: zenoh.Session, keys: KeySpace, robot: int, startup_timeout_s: float, stop: StopFlag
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

    mailbox = Mailbox(
        robot=robot,
        scenario=scenario,
        keys=keys,
        inbox=inbox,
        presence=presence,
        drops=drops,
        stop=stop,
    )
    neighbors = scenario.neighbors[robot]
    known = (robot, *neighbors)
    subscribers = [
        session.declare_subscriber(keys.state(j), inbox.on_sample(("state", j))) for j in known
    ] + [session.declare_subscriber(keys.best(i), inbox.on_sample(("best", i))) for i in neighbors]
    block = zenoh.CongestionControl.BLOCK
    best_pub = session.declare_publisher(keys.best(robot), congestion_control=block, express=True)
    report_pub = session.declare_publisher(
        keys.report(robot), congestion_control=block, express=True
    )
    alive = session.liveliness().declare_token(keys.alive_robot(robot))
    while not all(i in presence.alive for i in neighbors):
        event = inbox.get(stop, deadline)
        if event is None:
            missing = sorted(set(neighbors) - presence.alive)
            raise RunFailedError(f"neighbours {missing} not alive after {startup_timeout_s:g} s")
        mailbox.handle(event)
    warm_up(scenario, robot)
    ready = session.liveliness().declare_token(keys.ready_robot(robot))
    try:
        _steps(scenario, robot, mailbox, best_pub, report_pub)
    finally:
        if drops.total:
            log.warning("%s", drops.summary())
        for entity in (ready, alive, best_pub, report_pub, *subscribers, watch):
            entity.undeclare()


def _steps(
    scenario: Scenario,
    robot: int,
    mailbox: Mailbox,
    best_pub: zenoh.Publisher,
    report_pub: zenoh.Publisher,
) -> None:
    known = (robot, *scenario.neighbors[robot])
    previous = np.zeros((1, scenario.mpc.horizon_steps, 2))
    rngs = [robot_rng(scenario.run.seed, robot)]
    for k in range(scenario.step_count):
        states = mailbox.wait_states(known)
        problem = step_problem(scenario, k, states, (robot,))

        def publish(number: int, plan: np.ndarray, k: int = k) -> None:
            best_pub.put(encode_best(k, number, robot, plan))

        timing = StepTiming()
        result = _solve(scenario, problem, previous, rngs, mailbox.exchange(publish), timing)
        previous = result.plan
        report_pub.put(encode_report(_report(k, robot, result, timing, mailbox.drops.total)))
        mailbox.next_step()
    mailbox.finishing = True
    mailbox.wait_states((robot,))  # the states at t_K: the world has applied the last step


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


def _solve(
    scenario: Scenario,
    problem: StepProblem,
    previous: np.ndarray,
    rngs: list[np.random.Generator],
    exchange: Exchange,
    timing: StepTiming,
) -> StepResult:
    """CCPSO or the SQP baseline, as the scenario says (the same dispatch as in-process)."""
    if scenario.mpc.optimizer == "sqp":
        from agents.sqp import solve_step_sqp  # SciPy only where the baseline runs

        return solve_step_sqp(scenario, problem, previous, exchange, timing=timing)
    return solve_step(scenario, problem, previous, rngs, exchange, timing=timing)


def _report(k: int, robot: int, result: StepResult, timing: StepTiming, dropped: int) -> StepReport:
    return StepReport(
        k=k,
        robot=robot,
        input=result.plan[0, 0],
        plan=result.plan[0],
        repaired=bool(result.repaired[0]),
        terminal_residual=float(result.terminal_residual[0]),
        opening_residual=float(result.opening_residual[0]),
        generations=int(result.generations[0]),
        cost=float(result.cost[0]),
        cost_history=result.cost_history[0],
        compute_s=timing.compute_s,
        dropped_messages=dropped,
    )
