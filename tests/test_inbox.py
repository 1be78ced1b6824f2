"""The Inbox's channels: the main thread blocks on the Zenoh subscription it waits for, and
whatever else comes (a queued event, its deadline, a stop) still reaches it."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from types import SimpleNamespace

import pytest
import zenoh
from helpers import loopback_endpoint

from world.runtime import session as session_module
from world.runtime.session import Inbox, StopFlag, StopRequestedError, session_config

KEY = "inbox-test/robot/1/best"
TAG = ("best", 1)


@pytest.fixture
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two peer sessions linked on loopback: the receiver and a sender."""
    endpoint = loopback_endpoint()
    receiver = zenoh.open(session_config(listen=[endpoint]))
    try:
        sender = zenoh.open(session_config(connect=[endpoint]))
        try:
            yield receiver, sender
        finally:
            sender.close()
    finally:
        receiver.close()


def _channel_inbox(receiver: zenoh.Session, sender: zenoh.Session) -> Inbox:
    """An inbox with one channel on KEY that the sender's puts are known to reach."""
    inbox = Inbox()
    inbox.channel(receiver, KEY, TAG)
    deadline = time.perf_counter() + 10
    while time.perf_counter() < deadline:  # the subscription takes a moment to reach the sender
        sender.put(KEY, b"hello")
        if inbox.get(StopFlag(), time.perf_counter() + 0.3, TAG) is not None:
            break
    else:
        pytest.fail("the sender's puts never reached the channel")
    time.sleep(0.3)
    while inbox.poll() is not None:  # the other hellos
        pass
    return inbox


def test_a_channel_gives_its_samples_in_order(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    receiver, sender = pair
    inbox = _channel_inbox(receiver, sender)
    try:
        for n in range(5):
            sender.put(KEY, f"best {n}".encode())
        got = [inbox.get(StopFlag(), time.perf_counter() + 10, TAG) for _ in range(5)]
        assert [(e[0], e[1], e[2].to_bytes()) for e in got if e is not None] == [
            ("data", TAG, f"best {n}".encode()) for n in range(5)
        ]
    finally:
        inbox.close()


def test_a_queued_event_wakes_a_wait_on_a_channel(
    pair: tuple[zenoh.Session, zenoh.Session], monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the ticker slowed to a minute, only the wake-up can end the wait in time."""
    receiver, sender = pair
    inbox = _channel_inbox(receiver, sender)
    monkeypatch.setattr(session_module, "WAKE_TICK_S", 60.0)
    try:
        on_state = inbox.on_sample(("state", 0))
        later = threading.Timer(0.3, lambda: on_state(SimpleNamespace(payload=b"state")))
        later.start()
        start = time.perf_counter()
        event = inbox.get(StopFlag(), time.perf_counter() + 60, TAG)
        later.join()
        assert event == ("data", ("state", 0), b"state")
        assert time.perf_counter() - start < 30
    finally:
        inbox.close()


def test_a_wait_on_a_channel_keeps_its_deadline_and_its_stop(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    receiver, sender = pair
    inbox = _channel_inbox(receiver, sender)
    try:
        start = time.perf_counter()
        assert inbox.get(StopFlag(), start + 0.25, TAG) is None  # nothing sent: the deadline
        assert time.perf_counter() - start >= 0.25
        stop = StopFlag()
        threading.Timer(0.2, lambda: stop._handle(signal.SIGTERM, None)).start()
        with pytest.raises(StopRequestedError, match="SIGTERM"):
            inbox.get(stop, None, TAG)
    finally:
        inbox.close()


def test_the_wake_up_stays_in_its_session_and_a_forged_one_is_data(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """The token goes to this session's own subscribers only; bytes of its length from another
    process are a payload like any other, for the decoder to refuse and count."""
    receiver, sender = pair
    inbox = _channel_inbox(receiver, sender)
    seen: list[bytes] = []
    watcher = sender.declare_subscriber(KEY, lambda s: seen.append(s.payload.to_bytes()))
    try:
        time.sleep(0.3)
        inbox._channels[TAG].wake()
        assert inbox.get(StopFlag(), time.perf_counter() + 0.3, TAG) is None  # taken, no event
        forged = bytes(16)
        sender.put(KEY, forged)
        event = inbox.get(StopFlag(), time.perf_counter() + 10, TAG)
        assert event is not None and event[2].to_bytes() == forged
        time.sleep(0.3)
        assert seen == [forged]  # the sender saw its own put, never the wake-up
    finally:
        watcher.undeclare()
        inbox.close()
