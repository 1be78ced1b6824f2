"""The world process: owns the plant, publishes states, applies each step's inputs.

Each step the world publishes every robot's state at t_k with the step's roster (the robots
whose `ready` token it holds), collects the roster's reports, advances the plant by dt and
publishes the step's telemetry. lockstep: it waits until every roster robot that is still alive
has reported, at most a step timeout (then it fails the run). realtime: the world ticks at t0 +
k dt on the wall clock; step k's states go out at its tick (step 0's a lead-in, default two
periods, before it, while the robots stand still and their controllers make the first plan) and
its reports must arrive before t0 + (k + 1) dt. An agent that reports at its safe stop and goes
on refining marks that report not final, and its final one, if in by then, replaces it. A robot
without a report (dead, frozen, late, or outside the roster) follows the tail of its last plan,
then stands still (v = omega = 0). The record is built from the same arrays as the in-process
loop's, so a lockstep run without faults is the same record whatever the transport. After the
last step the world publishes the states at t_K (the agents' signal to leave) and waits briefly
for them to go.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from world.model.record import RunRecord, record_of
from world.model.scenario import Scenario
from world.model.steps import ClosedLoop
from world.runtime.cli import DEFAULT_CHECKPOINT_S, EXIT_FAILED, EXIT_OK, EXIT_STOPPED
from world.runtime.codec import DropCounter, StaleStepError, WireError
from world.runtime.host_cpu import CpuTimes, cpu_shares, read_cpu_times
from world.runtime.keys import KeySpace
from world.runtime.options import RunOptions
from world.runtime.served import encode_scenario
from world.runtime.session import (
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
from world.runtime.telemetry import encode_telemetry
from world.runtime.wire import Limits, StepReport, decode_report, encode_state

log = logging.getLogger("world")

# How long the world waits for the agents to leave after the last step.
LEAVE_TIMEOUT_S = 5.0
# Lockstep: the longest a step may wait for its reports, unless the slowest step so far times
# STEP_TIMEOUT_FACTOR is longer (a stuck agent, or a token held by another process, must not
# hold the run for good).
DEFAULT_STEP_TIMEOUT_S = 30.0
STEP_TIMEOUT_FACTOR = 10.0
# Real time: step 0's states go out this many periods before its tick by default; its agents
# start cold, all at once (docs/decisions.md, "A lead-in of two periods before step 0").
LEAD_IN_PERIODS = 2


class Checkpoints:
    """The record so far, written to the record's own path every `every_s` while the run goes
    on, built and written in a thread of its own so that no tick waits for the copy or the disk
    (the rows of applied steps no longer change): a world killed outright (SIGKILL, a crash)
    leaves the steps up to its last checkpoint, marked incomplete. The record written at the
    end takes the checkpoint's place."""

    def __init__(self, out: Path, every_s: float = DEFAULT_CHECKPOINT_S) -> None:
        self.out, self.every_s = out, every_s
        self.last = time.perf_counter()
        self.thread: threading.Thread | None = None

    def due(self) -> bool:
        if self.every_s <= 0 or time.perf_counter() - self.last < self.every_s:
            return False
        return self.thread is None or not self.thread.is_alive()

    def write(self, build: Callable[[], RunRecord]) -> None:
        self.last = time.perf_counter()
        self.thread = threading.Thread(
            target=self._save, args=(build,), name="checkpoint", daemon=True
        )
        self.thread.start()

    def _save(self, build: Callable[[], RunRecord]) -> None:
        try:
            build().save(self.out)
        except OSError as exc:
            log.warning("cannot write a checkpoint of the record to %s: %s", self.out, exc)

    def close(self) -> None:
        """Wait for the checkpoint being written, if any: the final record goes after it."""
        if self.thread is not None:
            self.thread.join()


class World:
    """The run's true states and its record so far; `run` drives it over a Zenoh session."""

    def __init__(
        self,
        scenario: Scenario,
        keys: KeySpace,
        stop: StopFlag,
        *,
        options: RunOptions | None = None,
        wait_viz_s: float = 0.0,
        wait_launcher_s: float = 0.0,
        gone_grace_s: float = 3.0,
        step_timeout_s: float = DEFAULT_STEP_TIMEOUT_S,
    ) -> None:
        self.options = options or RunOptions()
        self.step_timeout_s = step_timeout_s
        self.slowest_step_s = 0.0
        self.session: zenoh.Session | None = None
        self.client = False  # joined a router: losing it is named as such
        # Realtime: robots that hold their tokens but stopped reporting (a process holding a
        # dead agent's token, or a stuck agent), out of the roster until their tokens change.
        self.silent_since: dict[int, float] = {}
        self.heard: dict[int, float] = {}  # robot -> when its newest report came, late or not
        self.dropped: set[int] = set()
        # How long the world waits for a robot when every one has left (a router or a link
        # lost and coming back) before it fails the run.
        self.gone_grace_s = gone_grace_s
        self.mode = self.options.mode
        lead_in_s = self.options.lead_in_s
        self.wait_viz_s, self.wait_launcher_s = wait_viz_s, wait_launcher_s
        # realtime: step 0's states go out this long before its tick (None: LEAD_IN_PERIODS)
        self.lead_in_s = LEAD_IN_PERIODS * scenario.run.dt_s if lead_in_s is None else lead_in_s
        self.scenario = scenario
        self.keys = keys
        self.stop = stop
        self.limits = Limits.of(scenario)
        robots = scenario.robot_count
        self.loop = ClosedLoop(scenario)
        self.drops = DropCounter(log)
        self.agent_drops = np.zeros(robots, dtype=np.int64)
        self.injected = np.zeros((2, robots), dtype=np.int64)  # drops, delays
        self._cpu_mark: CpuTimes | None = None  # the CPU times when step _cpu_step began
        self._cpu_step = -1
        self.received: dict[int, float] = {}  # robot -> when its first report of this step came
        self.refined: set[int] = set()  # robots whose report of this step replaced one
        # Robot-steps (j, k) with a report after their step was applied, counted once each;
        # those whose applied report was not final had their input in time: a final one that
        # comes later is a late refinement (row "refinement_late"), not a late input.
        self.late_reports = 0
        self._late: set[tuple[int, int]] = set()
        self._unfinished: set[tuple[int, int]] = set()
        self.roster = np.ones(robots, dtype=bool)
        self.checkpoints: Checkpoints | None = None  # run_world writes the record's path
        self.inbox = Inbox()
        self.presence = Presence(keys)
        self.running = False
        self.reports: dict[int, StepReport] = {}

    @property
    def done(self) -> int:
        """Steps applied."""
        return self.loop.done

    def record(self, incomplete: str = "", steps: int | None = None) -> RunRecord:
        """The record of the steps applied so far (all of them after a complete run), or of
        the first `steps`; incomplete: why the run ended early."""
        return record_of(
            self.loop,
            dropped_messages=int(self.drops.total + self.agent_drops.sum()),
            injected_drops=self.injected[0],
            injected_delays=self.injected[1],
            incomplete=incomplete,
            steps=steps,
        )

    def run(self, session: zenoh.Session, *, startup_timeout_s: float) -> None:
        self.session = session
        entities = self._declare(session)
        # Declarations first, the token last: whoever sees the token can use all of them.
        token = session.liveliness().declare_token(self.keys.alive_world())
        try:
            self._wait_ready(startup_timeout_s)
            freeze_heap()
            self.running = True
            start = time.perf_counter()
            t0 = start + self.lead_in_s  # step 0's tick (realtime)
            for k in range(self.scenario.step_count):
                self._step(k, start, t0)
            final = self.scenario.step_count
            if self.mode == "realtime":  # the last step, too, lasts until its tick
                self._idle_until(t0 + final * self.scenario.run.dt_s, step=final)
            self._step_begins(final)
            self._publish_states(final, None)  # the agents' signal to leave
            self.running = False
            self._wait_leave()
        finally:
            if self._cpu_step == self.done - 1:  # stopped after applying a step: close it now
                self._step_begins(self.done)
            token.undeclare()
            for entity in entities:
                entity.undeclare()

    def _declare(self, session: zenoh.Session) -> list:
        """The world's subscribers (reports, presence), queryable and publishers."""
        keys, robots = self.keys, range(self.scenario.robot_count)
        served = self.options.to_wire()

        def serve(query: zenoh.Query) -> None:  # an agent joining once steps began is a restart
            reply = encode_scenario(self.scenario, keys.run_id, served, running=self.running)
            query.reply(keys.scenario(), reply)

        block = zenoh.CongestionControl.BLOCK
        # Real time: a step's states go through Zenoh's batching, not one wake-up of a link's
        # sender per state (docs/decisions.md, "Real-time states batched").
        express = self.mode != "realtime"
        self._state_pubs = [
            session.declare_publisher(keys.state(j), congestion_control=block, express=express)
            for j in robots
        ]
        # Observers must never stall the run: telemetry is dropped for a slow one.
        self._telemetry = session.declare_publisher(
            keys.telemetry(), congestion_control=zenoh.CongestionControl.DROP
        )
        return [
            *(
                session.declare_subscriber(keys.report(j), self.inbox.on_timed_sample(j))
                for j in robots
            ),
            session.declare_queryable(keys.scenario(), serve),
            session.liveliness().declare_subscriber(
                keys.presence(), self.inbox.on_presence, history=True
            ),
            *self._state_pubs,
            self._telemetry,
        ]

    def _step(self, k: int, start: float, t0: float) -> None:
        """Step k: its states out (in real time at its tick), its reports in, applied."""
        deadline = tick = None
        if self.mode == "realtime":
            tick = t0 + k * self.scenario.run.dt_s
            due = start if k == 0 else tick  # when the step's states go out
            self._idle_until(due, step=k)  # late reports of k - 1: counted, dropped
            self.loop.world_rows["tick_late_s"][k] = max(0.0, time.perf_counter() - due)
            deadline = tick + self.scenario.run.dt_s
        while (event := self.inbox.poll()) is not None:  # who is here now, before the roster
            self._handle(event, step=k)
        if not self.presence.ready:  # every robot gone: no run goes on without its robots
            self._wait_for_a_robot(k)
        self._step_begins(k)
        robots = range(self.scenario.robot_count)
        self.roster = np.array([j in self.presence.ready and j not in self.dropped for j in robots])
        began = time.perf_counter()
        self._publish_states(k, tick)
        self._collect(k, deadline)
        self.slowest_step_s = max(self.slowest_step_s, time.perf_counter() - began)
        if deadline is not None:
            self._note_silent(k)
        self._apply(k, deadline)
        self._telemetry.put(encode_telemetry(self.loop.telemetry(k)))
        if self.checkpoints is not None and self.checkpoints.due():
            why = (
                f"the world's last checkpoint, after step {k + 1} of {self.scenario.step_count}:"
                " the world ended without writing its record"
            )
            self.checkpoints.write(lambda: self.record(why, steps=k + 1))

    def _publish_states(self, k: int, tick: float | None) -> None:
        for j, publisher in enumerate(self._state_pubs):
            since_tick_s = None if tick is None else time.perf_counter() - tick
            state = encode_state(
                k, j, self.loop.states[k, j], self.roster, since_tick_s=since_tick_s
            )
            publisher.put(state)

    def _step_begins(self, k: int) -> None:
        """Step k begins (k = K: the run ends; or the run stopped after applying step k - 1):
        step k - 1's CPU shares, from its beginning to now."""
        now = read_cpu_times()
        if k > 0 and self._cpu_step == k - 1:
            shares = cpu_shares(self._cpu_mark, now)
            rows = self.loop.world_rows
            rows["cpu_stolen"][k - 1], rows["cpu_idle"][k - 1] = shares
        self._cpu_mark, self._cpu_step = now, k

    def _wait_ready(self, timeout_s: float) -> None:
        deadline = time.perf_counter() + timeout_s
        wanted = set(range(self.scenario.robot_count))
        while not wanted <= self.presence.ready:
            event = self.inbox.get(self.stop, deadline)
            if event is None:
                missing = sorted(wanted - self.presence.ready)
                raise RunFailedError(f"robots {missing} not ready after {timeout_s:g} s")
            self._handle(event, step=-1)  # no report is valid before its state is out
        # A recording and the launcher's watch should start at step 0, but an observer never
        # holds a run up for long.
        self._wait_for_observer("launcher", self.wait_launcher_s, lambda: self.presence.launcher)
        self._wait_for_observer("Rerun logger", self.wait_viz_s, lambda: self.presence.viz)

    def _wait_for_observer(self, name: str, wait_s: float, present: Callable[[], bool]) -> None:
        deadline = time.perf_counter() + wait_s
        while wait_s > 0 and not present():
            event = self.inbox.get(self.stop, deadline)
            if event is None:
                log.warning("no %s after %g s; running without", name, wait_s)
                return
            self._handle(event, step=-1)

    def _wait_for_a_robot(self, k: int) -> None:
        """Wait gone_grace_s for any robot to be back; else fail the run (the record keeps the
        steps done)."""
        until = time.perf_counter() + self.gone_grace_s
        while not self.presence.ready:
            event = self.inbox.get(self.stop, until)
            if event is None:
                steps = self.scenario.step_count
                if self.router_lost():
                    raise RunFailedError(
                        f"lost the router before step {k} of {steps}: no link to it, and it "
                        f"was not back within {self.gone_grace_s:g} s"
                    )
                raise RunFailedError(
                    f"every robot left the run before step {k} of {steps} and none came back "
                    f"within {self.gone_grace_s:g} s (the network lost?)"
                )
            self._handle(event, step=k)

    def router_lost(self) -> bool:
        """A client world with no link to a router (SIGKILLed, or the network cut)."""
        if not self.client or self.session is None:
            return False
        try:
            return not list(self.session.info.routers_zid())
        except zenoh.ZError:
            return True

    def _note_silent(self, k: int) -> None:
        """Realtime: a roster robot that holds its tokens but has sent no report for the gone
        grace is named and left out of the roster until its tokens change."""
        now = time.perf_counter()
        for j in np.flatnonzero(self.roster):
            j = int(j)
            if j in self.reports or j not in self.presence.alive:
                self.silent_since.pop(j, None)
                continue
            since = max(self.silent_since.setdefault(j, now), self.heard.get(j, -np.inf))
            if now - since > self.gone_grace_s:
                self.dropped.add(j)
                log.error(
                    "robot %d holds its tokens but sent no report for %.1f s (up to step %d): "
                    "left out of the run until its tokens change (a stuck agent, or another "
                    "process holding %s?)",
                    j,
                    now - since,
                    k,
                    self.keys.alive_robot(j),
                )

    def _idle_until(self, until: float, *, step: int) -> None:
        while (event := self.inbox.get(self.stop, until)) is not None:
            self._handle(event, step=step)

    def _collect(self, k: int, deadline: float | None) -> None:
        """Step k's reports: from every roster robot still alive (lockstep), or those in by
        the deadline (realtime); a robot whose report is not final is waited for until its
        final one or the deadline."""
        self.reports, self.received, self.refined = {}, {}, set()
        reports = self.reports
        if deadline is None:  # lockstep: bounded too, by the step timeout
            budget_s = max(self.step_timeout_s, STEP_TIMEOUT_FACTOR * self.slowest_step_s)
            until = time.perf_counter() + budget_s
        while True:
            waiting = [
                j
                for j in range(self.scenario.robot_count)
                if self.roster[j]
                and j in self.presence.alive
                and (j not in reports or not reports[j].final)
            ]
            if not waiting:
                return
            event = self.inbox.get(self.stop, deadline if deadline is not None else until)
            if event is None:
                if deadline is not None:
                    return
                raise RunFailedError(
                    f"step {k}: no report from robots {waiting} within {budget_s:g} s, though "
                    "they hold their tokens (a stuck agent, or another process holding a "
                    "robot's token?)"
                )
            self._handle(event, step=k, deadline=deadline)

    def _apply(self, k: int, deadline: float | None) -> None:
        # A refinement comes by the next step's end or never: older entries can go.
        self._unfinished = {late for late in self._unfinished if late[1] >= k - 1}
        self._unfinished.update((j, k) for j, report in self.reports.items() if not report.final)
        self.loop.apply(k, self.reports)
        rows = self.loop.rows
        for j, report in self.reports.items():
            rows["refined"][k, j] = j in self.refined
            if deadline is not None:
                rows["input_slack_s"][k, j] = deadline - self.received[j]
            self.agent_drops[j] = report.dropped_messages
            self.injected[:, j] = (report.injected_drops, report.injected_delays)

    def _wait_leave(self) -> None:
        deadline = time.perf_counter() + LEAVE_TIMEOUT_S
        while self.presence.alive:
            event = self.inbox.get(self.stop, deadline)
            if event is None:
                log.warning("robots %s still present at the end", sorted(self.presence.alive))
                return
            self._handle(event, step=self.scenario.step_count)  # all late now

    def _handle(self, event: Event, *, step: int, deadline: float | None = None) -> None:
        """One event; a report of `step` stamped after `deadline` (realtime: the world's
        thread woke late and found it queued) is late, as if it had come after the wait."""
        kind, tag, value = event
        if kind == "presence":
            parsed = self.keys.parse_presence(tag)
            if parsed is not None and parsed[1] is not None:  # its tokens changed: back in
                self.dropped.discard(parsed[1])
                self.silent_since.pop(parsed[1], None)
            left = self.presence.update(tag, value)
            if left is not None and self.running:
                log.warning("%s left the run during step %d", left, self.done)
            return
        robot: int = tag
        value, received_s = value
        self.heard[robot] = received_s
        source = self.keys.report(robot)
        earlier = self.reports.get(robot)
        try:
            report = decode_report(value, robot=robot, limits=self.limits, step=step)
            if earlier is not None and earlier.final:
                if self.mode == "lockstep":  # a second sender on a robot's key bends the run
                    raise RunFailedError(
                        f"two final reports of step {step} from robot {robot}: is another "
                        f"process publishing on {source}?"
                    )
                raise WireError(f"a second report for step {step}")
            if deadline is not None and received_s > deadline:
                raise StaleStepError(
                    f"report of step {step} came {1e3 * (received_s - deadline):.1f} ms after"
                    " its tick",
                    k=step,
                )
        except WireError as exc:
            if isinstance(exc, StaleStepError):
                self._count_late(robot, exc.k, first_in_time=exc.k == step and earlier is not None)
            self.drops.drop(source, exc)
            return
        self.reports[robot] = report
        if earlier is None:  # the input slack is the first report's: the one that is safe
            self.received[robot] = received_s
        elif report.generations > earlier.generations:
            self.refined.add(robot)

    def _count_late(self, robot: int, k: int, *, first_in_time: bool = False) -> None:
        late = (robot, k)
        if first_in_time or late in self._unfinished:
            # Its input came in time; its refinement after the tick.
            self._unfinished.discard(late)
            self.loop.rows["refinement_late"][k, robot] = True
        elif late not in self._late:  # after its deadline, or from a robot that froze
            self._late.add(late)
            self.late_reports += 1


def run_world(
    scenario: Scenario,
    keys: KeySpace,
    config: zenoh.Config,
    out: Path,
    *,
    startup_timeout_s: float,
    stop: StopFlag,
    options: RunOptions | None = None,
    wait_viz_s: float = 0.0,
    wait_launcher_s: float = 0.0,
    gone_grace_s: float = 3.0,
    step_timeout_s: float = DEFAULT_STEP_TIMEOUT_S,
    checkpoint_s: float = DEFAULT_CHECKPOINT_S,
) -> int:
    """Run the world until the scenario ends or a signal; write the record; the exit code.

    options: the run's options, served to the agents with the scenario; wait_launcher_s and
    wait_viz_s: once the robots are ready, wait up to this long for the launcher's and the
    Rerun logger's tokens; checkpoint_s: write the record so far this often (0: only at the end).
    """
    world = World(
        scenario,
        keys,
        stop,
        options=options,
        wait_viz_s=wait_viz_s,
        wait_launcher_s=wait_launcher_s,
        gone_grace_s=gone_grace_s,
        step_timeout_s=step_timeout_s,
    )
    world.client = json.loads(config.get_json("mode")) == "client"
    world.checkpoints = Checkpoints(out, checkpoint_s)
    try:
        session = open_session(config)
    except zenoh.ZError as exc:
        log.error("cannot open a Zenoh session: %s", str(exc).split(" at ")[0])
        return EXIT_FAILED
    # One line at the start and one at the end, on stdout: what a hand-run host needs.
    print(
        f"run {keys.run_id}: {scenario.robot_count} robots, {scenario.step_count} steps, "
        f"{world.mode}; waiting for the agents",
        flush=True,
    )
    code, incomplete = EXIT_OK, "the world stopped on an unexpected error"
    try:
        with closing(session, log):
            world.run(session, startup_timeout_s=startup_timeout_s)
        incomplete = ""
    except StopRequestedError as exc:
        log.warning("stopped by %s after %d of %d steps", exc, world.done, scenario.step_count)
        code, incomplete = EXIT_STOPPED, f"stopped by {exc}"
    except RunFailedError as exc:
        log.error("%s; the record holds the steps done, marked incomplete", exc)
        code, incomplete = EXIT_FAILED, str(exc)
    finally:
        world.checkpoints.close()
        record = world.record(incomplete)
        record.save(out)
        end = "complete" if not incomplete else "INCOMPLETE"
        print(
            f"run {keys.run_id}: {end}, {world.done} of {scenario.step_count} steps, "
            f"E_T {float(record.E_T):.4f}, e(t_f) {float(record.error[-1]):.4f}; record {out}",
            flush=True,
        )
    if world.late_reports:
        log.warning("%d reports came after their step was applied (ignored)", world.late_reports)
    late_refinements = int(world.loop.rows["refinement_late"].sum())
    if late_refinements:  # in the record and the launcher's summary too
        log.info(
            "%d refined reports came after their step's tick (its first report was applied)",
            late_refinements,
        )
    missing = int(world.loop.rows["input_missing"][: world.done].sum())
    if missing:
        log.warning("%d robot-steps without a report followed their plan's tail", missing)
    if world.drops.bad:  # the agents name their own bad payloads
        log.warning(
            "%s; the agents dropped %d bad or stale payloads",
            world.drops.summary(),
            int(world.agent_drops.sum()),
        )
    return code
