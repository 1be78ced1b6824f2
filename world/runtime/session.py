"""What the run's processes share: Zenoh session configs, stop signals, an inbox, presence."""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import os
import queue
import re
import secrets
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from world.runtime.codec import WireError
from world.runtime.keys import KeySpace

MODES = ("peer", "client", "router")
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# A client or peer retries a link it lost (or could not open yet) this often.
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}

# A Unix socket's path must fit in sun_path, 108 bytes with its NUL; 100 leaves a margin.
UNIX_SOCKET = "unixsock-stream/"
MAX_SOCKET_PATH = 100

_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})")


def check_endpoint(endpoint: str) -> str:
    """`proto/host:port`, e.g. tcp/127.0.0.1:7447 or tcp/[::1]:7447 (port 0: any free one)."""
    match = _ENDPOINT.fullmatch(endpoint)
    if match is None or int(match.group(3)) > 65535:
        raise WireError(
            f"endpoint: must be proto/host:port (e.g. {DEFAULT_ENDPOINT}), got {endpoint!r}"
        )
    return endpoint


def check_link_endpoint(endpoint: str) -> str:
    """check_endpoint's form, or `unixsock-stream/ABSOLUTE_PATH`: a Unix socket, which links
    processes on this host only (what the launcher's agents listen on in a loopback mesh)."""
    if not endpoint.startswith(UNIX_SOCKET):
        return check_endpoint(endpoint)
    path = endpoint.removeprefix(UNIX_SOCKET)
    if not path.startswith("/") or "\0" in path or len(path.encode()) > MAX_SOCKET_PATH:
        raise WireError(
            f"endpoint: a Unix socket must be {UNIX_SOCKET}ABSOLUTE_PATH of at most "
            f"{MAX_SOCKET_PATH} bytes, got {endpoint!r}"
        )
    return endpoint


def unix_socket_endpoint(folder: Path, name: str) -> str | None:
    """The endpoint of a Unix socket `name` in `folder`, or None when its path is too long."""
    path = f"{folder.resolve()}/{name}.sock"
    return None if len(path.encode()) > MAX_SOCKET_PATH else UNIX_SOCKET + path


def session_settings(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    connect_timeout_s: float = 60.0,
    lease_s: float | None = None,
    gossip: bool = True,
) -> dict[str, Any]:
    """The settings of session_config as a plain dict in Zenoh's configuration layout."""
    if mode not in MODES:
        raise WireError(f"mode: must be one of {', '.join(MODES)}, got {mode!r}")
    listen = [check_link_endpoint(e) for e in listen]
    connect = [check_link_endpoint(e) for e in connect]
    if mode == "peer" and not listen:
        listen = [LOOPBACK_ANY_PORT]
    if mode == "client" and (listen or not connect):
        raise WireError("client mode: needs a router to --connect to and listens on nothing")
    if mode == "router" and not listen:
        raise WireError("router mode: needs an endpoint to listen on")
    settings: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}},
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect, "retry": dict(CONNECT_RETRY)},
    }
    if mode == "client":
        settings["connect"]["timeout_ms"] = round(connect_timeout_s * 1000)
    if not gossip:
        settings["scouting"]["gossip"] = {"enabled": False}
    if lease_s is not None:
        settings["transport"] = {"link": {"tx": {"lease": round(lease_s * 1000)}}}
    return settings


def session_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    connect_timeout_s: float = 60.0,
    lease_s: float | None = None,
    gossip: bool = True,
) -> zenoh.Config:
    """A Zenoh config with multicast scouting off and only the given endpoints.

    peer: listens on `listen` (default: any free loopback port, so that gossip can link every
    peer of the run directly; peers do not route for each other), connects to `connect`;
    without gossip it links only to `connect` and to the peers that connect to it.
    client: connects to the router at `connect`, waiting up to connect_timeout_s for it.
    router: listens on `listen`, routes for clients (no zenohd binary needed).
    lease_s: how long a silent (e.g. SIGSTOPped) session keeps its liveliness tokens.
    """
    settings = session_settings(
        mode=mode,
        listen=listen,
        connect=connect,
        connect_timeout_s=connect_timeout_s,
        lease_s=lease_s,
        gossip=gossip,
    )
    return insert_settings(zenoh.Config(), settings)


def insert_settings(
    config: zenoh.Config, settings: Mapping[str, Any], path: str = ""
) -> zenoh.Config:
    """`config` with `settings` inserted leaf by leaf, so that what `config` had elsewhere stays
    (a user's file under ours). A section Zenoh keeps unset (e.g. connect/retry) takes no leaf:
    it is inserted whole. A value Zenoh refuses raises zenoh.ZError naming its path."""
    for key, value in settings.items():
        here = f"{path}/{key}" if path else key
        if isinstance(value, Mapping) and value:
            try:
                insert_settings(config, value, here)
            except zenoh.ZError as exc:
                try:
                    config.insert_json5(here, json.dumps(value))
                except zenoh.ZError:
                    raise exc from None
        else:
            try:
                config.insert_json5(here, json.dumps(value))
            except zenoh.ZError as exc:
                raise zenoh.ZError(f"{here}: {exc}") from None
    return config


def flatten(settings: Mapping[str, Any], path: str = "") -> list[tuple[str, Any]]:
    """(slash path, value) for every non-object leaf, in order: what insert_json5 takes."""
    out: list[tuple[str, Any]] = []
    for key, value in settings.items():
        here = f"{path}/{key}" if path else key
        if isinstance(value, Mapping) and value:
            out += flatten(value, here)
        else:
            out.append((here, value))
    return out


class StopRequestedError(Exception):
    """SIGINT or SIGTERM arrived: finish cleanly."""


class RunFailedError(Exception):
    """The run cannot go on (a process left, a deadline passed); the message says why."""


class StopFlag:
    """Set by the first SIGINT or SIGTERM; later ones are ignored so that shutdown can finish."""

    def __init__(self) -> None:
        self.signal: int | None = None

    def install(self) -> StopFlag:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal is None:
            self.signal = signum

    def __bool__(self) -> bool:
        return self.signal is not None

    def check(self) -> None:
        if self.signal is not None:
            raise StopRequestedError(signal.Signals(self.signal).name)


@contextlib.contextmanager
def signals_kill() -> Iterator[None]:
    """While Zenoh opens (a call Python cannot interrupt), let SIGINT/SIGTERM end the process."""
    previous = {s: signal.signal(s, signal.SIG_DFL) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


# Zenoh's runtimes (rx, tx, net, acc, app) on one worker thread unless the user set
# ZENOH_RUNTIME: a message wakes one thread, not several (docs/decisions.md, "One Zenoh
# worker thread per agent").
ONE_THREAD_RUNTIME = (
    "(rx: (handover: app), tx: (handover: app), net: (handover: app), "
    "acc: (handover: app), app: (worker_threads: 1))"
)


def open_session(config: zenoh.Config, *, one_zenoh_thread: bool = False) -> zenoh.Session:
    """zenoh.open, with SIGINT/SIGTERM able to end a process stuck in it.

    one_zenoh_thread: run Zenoh on one worker thread (ONE_THREAD_RUNTIME) unless the
    environment says otherwise; it must come before the process's first session.
    """
    if one_zenoh_thread:
        os.environ.setdefault("ZENOH_RUNTIME", ONE_THREAD_RUNTIME)
    with signals_kill():
        return zenoh.open(config)


@contextlib.contextmanager
def closing(session: zenoh.Session, log: logging.Logger) -> Iterator[zenoh.Session]:
    """Use the session, then close it. A close that times out (peers gone at once, or a
    loaded machine) is logged, not raised: the process's own outcome stands."""
    try:
        yield session
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:
            log.warning("the Zenoh session did not close cleanly: %s", str(exc).split(" at ")[0])


# ---------------------------------------------------------------------------------------------
# Receiving


def freeze_heap() -> None:
    """Exempt everything alive now (modules, compiled kernels, the session) from the garbage
    collector's full passes; call once, when start-up is done. Agents that allocate alike
    would run a long pass in the same steps (docs/decisions.md, "A frozen start-up heap")."""
    gc.collect()
    gc.freeze()


# ("data", tag, payload) from a subscriber, ("timed", tag, (payload, perf_counter at receipt))
# from a timed one, ("presence", key, present) from liveliness.
Event = tuple[str, Any, Any]


# A main thread blocked on a channel is woken this often (to check its stop flag and deadline).
WAKE_TICK_S = 0.1
# Bests a channel holds before Zenoh's receiving task waits for the main thread (a lockstep
# neighbour is never more than a few ahead).
CHANNEL_CAPACITY = 1024


class _Channel:
    """One subscription the main thread receives from itself: Zenoh's receiving task hands each
    sample straight to it, with no Python callback thread in between."""

    def __init__(
        self, session: zenoh.Session, key: str, tag: Any, timed: bool, token: bytes
    ) -> None:
        self.session, self.key, self.tag, self.timed, self.token = session, key, tag, timed, token
        self.subscriber = session.declare_subscriber(
            key, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY)
        )

    def wake(self) -> None:
        """Unblock a recv on this channel: the token, put to this session's subscribers only."""
        with contextlib.suppress(zenoh.ZError):  # the session is closing: nobody waits
            self.session.put(self.key, self.token, allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def event(self, sample: zenoh.Sample) -> Event | None:
        """The sample as an Inbox event; None for a wake-up."""
        payload = sample.payload
        if len(payload) == len(self.token) and payload.to_bytes() == self.token:
            return None
        if self.timed:
            return ("timed", self.tag, (payload, time.perf_counter()))
        return ("data", self.tag, payload)


class Inbox:
    """Everything a process receives.

    Zenoh callbacks only enqueue, so subscribers always drain and a reliable publisher never
    blocks on this process; the main loop decodes and validates. Subscriptions made with
    `channel` skip the callback thread: the main thread receives from Zenoh itself, blocking on
    the channel it waits for; anything queued meanwhile, and a ticker every WAKE_TICK_S, wake it
    with a token only this session sees. Events of one subscription keep their order.
    """

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue[Event] = queue.SimpleQueue()
        self._channels: dict[Any, _Channel] = {}
        self._blocked: _Channel | None = None  # the channel the main thread is blocked on
        self._token = secrets.token_bytes(16)  # a wake-up: no other process can send it
        self._closed = threading.Event()

    def _enqueue(self, event: Event) -> None:
        self._queue.put(event)
        blocked = self._blocked  # read after the put: see get()
        if blocked is not None:
            blocked.wake()

    def on_sample(self, tag: Any) -> Callable[[zenoh.Sample], None]:
        enqueue = self._enqueue

        def on_sample(sample: zenoh.Sample) -> None:
            enqueue(("data", tag, sample.payload))

        return on_sample

    def on_timed_sample(self, tag: Any) -> Callable[[zenoh.Sample], None]:
        """on_sample, with the time the sample came (a busy main loop may see it later)."""
        enqueue, now = self._enqueue, time.perf_counter

        def on_timed_sample(sample: zenoh.Sample) -> None:
            enqueue(("timed", tag, (sample.payload, now())))

        return on_timed_sample

    def on_presence(self, sample: zenoh.Sample) -> None:
        self._enqueue(("presence", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def channel(
        self, session: zenoh.Session, key: str, tag: Any, *, timed: bool = False
    ) -> zenoh.Subscriber:
        """Subscribe to `key` through a channel (events tagged `tag`; timed: with the time the
        main thread took each); the subscriber, for the caller to undeclare."""
        channel = _Channel(session, key, tag, timed, self._token)
        if not self._channels:
            threading.Thread(target=self._tick, name="inbox-ticker", daemon=True).start()
        self._channels[tag] = channel
        return channel.subscriber

    def _tick(self) -> None:
        while not self._closed.wait(WAKE_TICK_S):
            blocked = self._blocked
            if blocked is not None:
                blocked.wake()

    def close(self) -> None:
        """Stop the ticker (before the session closes)."""
        self._closed.set()

    def poll(self, first: _Channel | None = None) -> Event | None:
        """The next event if one is queued, else None (no wait); first: the channel to look at
        before the others."""
        if not self._queue.empty():
            return self._queue.get_nowait()
        if first is not None and (event := self._take(first)) is not None:
            return event
        for channel in self._channels.values():
            if (event := self._take(channel)) is not None:
                return event
        return None

    @staticmethod
    def _take(channel: _Channel) -> Event | None:
        while (sample := channel.subscriber.try_recv()) is not None:
            event = channel.event(sample)
            if event is not None:
                return event
        return None

    def get(
        self, stop: StopFlag, deadline: float | None = None, awaiting: Any = None
    ) -> Event | None:
        """The next event; None once `deadline` (perf_counter) passes. Raises StopRequestedError.
        awaiting: the tag of the channel the caller waits for, to block on (its deadline then
        holds to within WAKE_TICK_S)."""
        channel = self._channels.get(awaiting) if awaiting is not None else None
        while True:
            stop.check()
            event = self.poll(channel)
            if event is not None:
                return event
            wait_s = WAKE_TICK_S
            if deadline is not None:
                wait_s = min(wait_s, deadline - time.perf_counter())
                if wait_s <= 0:
                    return None
            if channel is None:
                try:
                    return self._queue.get(timeout=wait_s)
                except queue.Empty:
                    continue
            # Blocked first, then one more poll: an event queued before the flag was set is
            # seen here, one queued after it wakes the channel.
            self._blocked = channel
            try:
                event = self.poll(channel)
                if event is not None:
                    return event
                sample = channel.subscriber.recv()
            finally:
                self._blocked = None
            event = channel.event(sample)
            if event is not None:
                return event


class Presence:
    """Which of the run's processes hold their liveliness tokens."""

    def __init__(self, keys: KeySpace) -> None:
        self.keys = keys
        self.world = False
        self.viz = False  # the Rerun logger is subscribed to the telemetry
        self.launcher = False  # the launcher has seen every process ready
        self.alive: set[int] = set()
        self.ready: set[int] = set()

    def update(self, key: str, present: bool) -> str | None:
        """Apply one token change; returns "world" or "robot j" when that process left."""
        parsed = self.keys.parse_presence(key)
        if parsed is None:
            return None
        kind, robot = parsed
        if kind == "viz":
            self.viz = present
            return None
        if kind == "launcher":
            self.launcher = present
            return None
        if robot is None:
            left = self.world and not present
            self.world = present
            return "world" if left else None
        tokens = self.alive if kind == "alive" else self.ready
        left = robot in tokens and not present
        if present:
            tokens.add(robot)
        else:
            tokens.discard(robot)
        return f"robot {robot}" if left and kind == "alive" else None
