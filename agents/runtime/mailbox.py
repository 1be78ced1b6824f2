"""What an agent has received, and its rounds: states by step, neighbours' bests by number.

The Mailbox decodes each event from the agent's Inbox (states, bests, presence), keeps what
the current step needs, and gives the solver its exchange: publish this robot's plan of number
l, wait for the neighbours' plans of the same number (or, in real time, their newest within a
bounded lag), and hand them over.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from agents.mpc.solver import Exchange
from agents.runtime.clock import TickSchedule
from agents.runtime.options import AgentOptions
from agents.runtime.trace import RoundTrace
from world.model.plant import aged_plan
from world.model.scenario import Scenario
from world.runtime.codec import DropCounter, WireError
from world.runtime.keys import KeySpace
from world.runtime.options import POLISH_MAX_LAG
from world.runtime.session import Event, Inbox, Presence, RunFailedError, StopFlag
from world.runtime.wire import BestWire, Limits, StateMessage, decode_state

log = logging.getLogger("agent")

# The longest any wait without a deadline of its own goes with nothing it waits for: then the
# run has hung (a neighbour pushed out of step by a forged best, a silent world that holds its
# token), and the agent fails naming what it waited for. Far above an honest wait: a lockstep
# step of 50 robots on two cores, or the start of a 50-agent run.
STALL_ALARM_S = 120.0


class ResyncError(Exception):
    """This robot's state for a later step arrived mid-step (it froze, or overran its
    deadline, and the world went on): abandon the step and join the newest one."""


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
        # Any exchange number of the step is accepted (rounds that may time out).
        self.open_window = (
            self.options.round_budget_s is not None or self.options.mode == "realtime"
        )
        self.nbr_index, self.nbr_weight = scenario.neighbor_table()
        self.dt_s = scenario.run.dt_s
        self.ticks = TickSchedule(self.dt_s)
        self.any_number = range(0, self.limits.generations + 1)
        self.polished_after = scenario.ccpso.generations - scenario.ccpso.polish_generations
        self.wire = BestWire(self.limits)
        self.stall_alarm_s = STALL_ALARM_S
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
        self.trace: RoundTrace | None = None
        self.taken: tuple[int, int] = (-1, -1)  # (k, number) of the last best taken

    def traced(self, trace: RoundTrace) -> None:
        """Time the waits and the handling of events into `trace` (scripts.bench_floor)."""
        self.trace = trace
        get, handle = self.inbox.get, self.handle
        clock = time.perf_counter

        def timed_get(
            stop: StopFlag, deadline: float | None = None, awaiting: Any = None
        ) -> Event | None:
            start = clock()
            try:
                return get(stop, deadline, awaiting)
            finally:
                trace.waited_s += clock() - start

        def timed_handle(event: Event) -> bool:
            start = clock()
            taken = handle(event)
            spent = clock() - start
            if event[0] == "presence" or event[1][0] != "best":
                trace.other_s += spent
                return taken
            trace.best_s += spent
            if event[0] == "timed" and self.taken[0] >= 0:
                trace.receipts.append((*self.taken, event[1][1], event[2][1]))
            self.taken = (-1, -1)
            return taken

        self.inbox = _TimedInbox(self.inbox, timed_get)  # type: ignore[assignment]
        self.handle = timed_handle  # type: ignore[method-assign]

    def wait_for(
        self,
        done: Callable[[], bool],
        until: float | None = None,
        waiting_for: Callable[[], str] | None = None,
        awaiting: Callable[[], Any] | None = None,
    ) -> bool:
        """Handle events until done() (True) or `until` passes (False). Without `until`, at
        most stall_alarm_s: then RunFailedError naming waiting_for(). awaiting(): the tag of
        the inbox channel the next event that matters comes on (None: any)."""
        alarm = None
        if until is None:
            alarm = time.perf_counter() + self.stall_alarm_s
        while not done():
            if self.in_step and self.newest_own_step > self.step:
                raise ResyncError
            if self.world_gone_at is not None:
                gone_s = time.perf_counter() - self.world_gone_at
                if gone_s > self.options.world_grace_s:
                    raise RunFailedError(f"the world left the run during step {self.step}")
            wake = until if alarm is None else alarm
            if self.world_gone_at is not None:
                wake = min(wake, self.world_gone_at + self.options.world_grace_s + 0.01)
            event = self.inbox.get(self.stop, wake, awaiting() if awaiting is not None else None)
            if event is not None:
                self.handle(event)
                continue
            now = time.perf_counter()
            if until is not None and now >= until:
                return done()
            if alarm is not None and now >= alarm and not done():
                raise self._stalled(waiting_for() if waiting_for is not None else "an event")
        return True

    def begin_step(self) -> StateMessage:
        """Wait for this robot's state of the current step or a later one (the newest wins:
        a robot that fell behind joins the world's present step)."""
        self.wait_for(
            lambda: any(self.robot in got for got in self.state_msgs.values()),
            waiting_for=lambda: f"this robot's state from the world (step {self.step} or later)",
        )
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
            seen = self.arrival.get(k, time.perf_counter()) - own.since_tick_s
            self.deadline = self.ticks.tick(k, seen) + self.dt_s - self.options.margin_s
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
                self.wait_for(lambda j=j: j in got, waiting_for=lambda j=j: f"robot {j}'s state")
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
        # (slot, neighbour) of the slots with a neighbour: padding slots stay zero
        filled = [(slot, int(nbr_index[slot])) for slot in range(width) if nbr_weight[slot] > 0]
        budget_s = self.options.round_budget_s
        max_lag = self.options.max_lag
        lag = self.round_lag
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
                if until is None:
                    self._await_round(number)
                else:
                    self._wait_round(number, until)
                plan_of, wanted = self._plan_of, number
            else:
                wanted = max(0, number - lag(number))
                self.drain()
                self.wait_for(
                    lambda: all(newest_number(i) >= wanted for i in self.participants()), until
                )
                plan_of = self._newest_plan_of
            out = np.zeros((1, width, *plans.shape[1:]))
            for slot, i in filled:
                out[0, slot] = plan_of(i, wanted)
            self.number = number + 1
            return out

        return exchange

    def _wait_round(self, number: int, until: float | None) -> None:
        """Handle events until every participant's best of `number` is in, or `until` passes."""
        self.wait_for(
            lambda: all((number, i) in self.bests for i in self.participants()),
            until,
            lambda: self._missing(number),
            lambda: self._awaited(number),
        )

    def _await_round(self, number: int) -> None:
        """_wait_round(number, None) in a loop of its own: every round of a lockstep run comes
        here, so it blocks on the channel of the first best missing with no callables to build
        and call; the rare cases that need more (the world gone, a later state of this robot)
        go to wait_for, and the alarm is wait_for's."""
        get, handle, stop, awaited = self.inbox.get, self.handle, self.stop, None
        alarm = time.perf_counter() + self.stall_alarm_s
        while True:
            bests = self.bests
            for i in self.participants():
                if (number, i) not in bests:
                    awaited = ("best", i)
                    break
            else:
                return
            if self.world_gone_at is not None or (
                self.in_step and self.newest_own_step > self.step
            ):
                self._wait_round(number, None)
                return
            event = get(stop, alarm, awaited)
            if event is not None:
                handle(event)
            elif time.perf_counter() >= alarm:
                raise self._stalled(self._missing(number))

    def _stalled(self, what: str) -> RunFailedError:
        """The stall alarm's failure: waited stall_alarm_s for `what`."""
        waited = f"waited {self.stall_alarm_s:g} s"
        return RunFailedError(f"step {self.step}: {waited} for {what}, in vain")

    def round_lag(self, number: int) -> int:
        """With a max_lag (real time): how far behind a neighbour's newest best may be in round
        `number`, at most POLISH_MAX_LAG in the last polish_generations of the L
        (docs/decisions.md, "A loose lag while the swarm searches")."""
        max_lag = self.options.max_lag
        assert max_lag is not None, "exact rounds have no lag"
        if number > self.polished_after:
            return min(max_lag, POLISH_MAX_LAG)
        return max_lag

    def _awaited(self, number: int) -> tuple[str, int] | None:
        """The tag of the first best of `number` a round still waits for."""
        for i in self.participants():
            if (number, i) not in self.bests:
                return ("best", i)
        return None

    def _missing(self, number: int) -> str:
        """The bests of `number` a round still waits for, and each one's newest: for the alarm."""
        missing = [i for i in self.participants() if (number, i) not in self.bests]
        return ", ".join(
            f"robot {i}'s best {number} (its newest: {self.step_newest_number(i)})" for i in missing
        )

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
            if kind != "presence" and tag[0] == "best":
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
                    if self.options.mode == "lockstep":  # a second world on the run's keys
                        raise RunFailedError(
                            f"two states of step {msg.k} for robot {sender}: is another "
                            f"process publishing on {self.keys.state(sender)}?"
                        )
                    raise WireError(f"a second state for step {msg.k}")
                got[sender] = msg
                self.known_states[sender] = msg.state
                if sender == self.robot:  # the deadline counts from when the state came
                    self.arrival[msg.k] = time.perf_counter() if received_s is None else received_s
                    self.newest_own_step = max(self.newest_own_step, msg.k)
            else:
                window = self.open_window
                # Exact rounds decode any number of the step too: a neighbour pushed ahead (a
                # forged best let it skip a wait) must not see its bests dropped for good, and a
                # second best of a number must be seen even after its round.
                best = self.wire.decode(
                    value,
                    robot=sender,
                    step=self.step,
                    numbers=self.any_number,
                    ahead=1 if window else 0,
                )
                if best.k > self.step:
                    self.next_bests.append((best.number, sender, best.plan))
                    return False
                if not window and best.number <= self.step_newest_number(sender):
                    raise RunFailedError(  # one sender's bests of a step come once, in order
                        f"a second best of number {best.number} of step {best.k} from robot "
                        f"{sender} (or one out of order): is another process publishing on "
                        f"{self.keys.best(sender)}?"
                    )
                if (best.number, sender) in self.bests:
                    raise WireError(f"a second best of number {best.number}")
                if not window and best.number < self.number:  # a round that did not wait
                    raise WireError(f"stale: exchange number {best.number}, expected {self.number}")
                self._note_newest(sender, best.number, best.plan)
                self.taken = (best.k, best.number)
                if best.number >= self.number:
                    self.bests[(best.number, sender)] = best.plan
                return True
        except WireError as exc:  # a stale one was sent before its sender knew the step ended
            key = self.keys.state(sender) if what == "state" else self.keys.best(sender)
            self.drops.drop(key, exc)
        return False


class _TimedInbox:
    """An Inbox whose blocking `get` is timed (polls are not waits)."""

    def __init__(self, inbox: Inbox, get: Callable[..., Event | None]) -> None:
        self.poll = inbox.poll
        self.get = get
