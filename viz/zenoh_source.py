"""The logger of a distributed run: subscribe to the world's telemetry on Zenoh, feed the sinks.

The world publishes telemetry with CongestionControl.DROP, so this process can be slow, stopped
or killed without the control loop noticing. It subscribes with a callback that only enqueues,
waits for the world's token, takes the scenario from --scenario or the world's queryable, opens
its sinks, then declares its own liveliness token (a launcher may wait for it before starting
the agents, so that no step is missed), and ends when the last step arrives or the world's
token goes.
"""

from __future__ import annotations

import argparse
import logging
import time

import zenoh

from viz.options import VizOptions, viz_token_key
from viz.runner import (
    DRAIN_S,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_STOPPED,
    Session,
    fail,
    read_scenario_file,
)
from world.model.scenario import Scenario
from world.runtime.cli import config_from_args
from world.runtime.codec import DropCounter, WireError
from world.runtime.keys import KeySpace
from world.runtime.served import decode_scenario
from world.runtime.session import (
    Inbox,
    Presence,
    StopFlag,
    StopRequestedError,
    closing,
    open_session,
)
from world.runtime.telemetry import decode_telemetry
from world.runtime.wire import Limits

log = logging.getLogger("viz")
QUERY_TIMEOUT_S = 5.0


def from_zenoh(args: argparse.Namespace, options: VizOptions, stop: StopFlag) -> int:
    try:
        keys = KeySpace(args.run_id, args.prefix)
        config = config_from_args(args, listen_default=None, peer_default=None, member="viewer")
    except WireError as exc:
        fail(str(exc))
    if not args.startup_timeout > 0:
        fail(f"--startup-timeout: must be > 0, got {args.startup_timeout}")
    scenario = read_scenario_file(args.scenario) if args.scenario is not None else None
    try:
        session = open_session(config)
    except zenoh.ZError as exc:
        log.error("cannot open a Zenoh session: %s", str(exc).split(" at ")[0])
        return EXIT_FAILED
    with closing(session, log):
        return _run(session, keys, scenario, args, options, stop)


def _run(
    session: zenoh.Session,
    keys: KeySpace,
    scenario: Scenario | None,
    args: argparse.Namespace,
    options: VizOptions,
    stop: StopFlag,
) -> int:
    inbox = Inbox()
    telemetry_sub = session.declare_subscriber(keys.telemetry(), inbox.on_sample("telemetry"))
    presence_sub = session.liveliness().declare_subscriber(
        keys.presence(), inbox.on_presence, history=True
    )
    follower = _Follower(session, keys, inbox, stop)
    try:
        code = follower.follow(scenario, args, options)
    except StopRequestedError:
        code = EXIT_STOPPED
    except WireError as exc:
        log.error("%s", exc)
        code = EXIT_FAILED
    finally:
        if follower.token is not None:
            follower.token.undeclare()
        telemetry_sub.undeclare()
        presence_sub.undeclare()
    if follower.viz is not None:
        code = follower.viz.finish(stop, code, args.owner)
    return code


class _Follower:
    """Follows one run's telemetry into a viz Session (created once the scenario is known)."""

    def __init__(
        self, session: zenoh.Session, keys: KeySpace, inbox: Inbox, stop: StopFlag
    ) -> None:
        self.session = session
        self.keys = keys
        self.inbox = inbox
        self.stop = stop
        self.presence = Presence(keys)
        self.drops = DropCounter(log)
        self.viz: Session | None = None
        self.limits: Limits | None = None
        self.token: zenoh.LivelinessToken | None = None

    def follow(
        self, scenario: Scenario | None, args: argparse.Namespace, options: VizOptions
    ) -> int:
        early: list[object] = []
        deadline = time.perf_counter() + args.startup_timeout
        while not self.presence.world:
            event = self.inbox.get(self.stop, deadline)
            if event is None:
                log.error("no world for run %s after %g s", self.keys.run_id, args.startup_timeout)
                return EXIT_FAILED
            kind, tag, value = event
            if kind == "presence":
                self.presence.update(tag, value)
            else:
                early.append(value)
        if scenario is None:
            scenario = _ask_scenario(self.session, self.keys)
        self.limits = Limits.of(scenario)
        self.viz = Session(scenario, options, args.recording_id or self.keys.run_id)
        # Subscribed, sinks open: from now on no step is lost (a launcher may wait for this).
        self.token = self.session.liveliness().declare_token(viz_token_key(self.keys))
        last = scenario.step_count - 1
        if any(self._take(payload) == last for payload in early):
            return EXIT_OK
        while True:
            event = self.inbox.get(self.stop, None)
            assert event is not None  # without a deadline, get returns an event or raises
            kind, tag, value = event
            if kind == "presence":
                if self.presence.update(tag, value) == "world":
                    self._drain()
                    return EXIT_OK
            elif self._take(value) == last:
                return EXIT_OK

    def _take(self, payload: object) -> int:
        """Decode and submit one telemetry payload; its step, or -1 if it was dropped."""
        assert self.viz is not None and self.limits is not None
        try:
            telemetry = decode_telemetry(payload, limits=self.limits)  # type: ignore[arg-type]
        except WireError as exc:
            self.drops.drop(self.keys.telemetry(), exc)
            return -1
        self.viz.submit(telemetry)
        return telemetry.k

    def _drain(self) -> None:
        """Telemetry that was still on its way when the world's token went."""
        deadline = time.perf_counter() + DRAIN_S
        while (event := self.inbox.get(self.stop, deadline)) is not None:
            if event[0] == "data":
                self._take(event[2])


def _ask_scenario(session: zenoh.Session, keys: KeySpace) -> Scenario:
    """The world's queryable answers with the resolved scenario (its token is already seen)."""
    for reply in session.get(keys.scenario(), timeout=QUERY_TIMEOUT_S):
        if reply.ok is not None:
            return decode_scenario(reply.ok.payload, run_id=keys.run_id)
    raise WireError(f"the world of run {keys.run_id} did not send its scenario")
