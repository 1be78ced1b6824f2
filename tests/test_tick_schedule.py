"""Real-time deadlines from the world's tick schedule: a state's arrival less its since_tick_s
is its tick late by the state's delivery, so an agent takes the world's schedule (t0 + k dt)
through the fastest delivery of its last TICK_WINDOW states, never earlier than the true tick.
"""

from __future__ import annotations

import numpy as np
import pytest
from mailboxes import robot_0_mailbox

from agents.runtime.clock import TICK_WINDOW, TickSchedule
from agents.runtime.mailbox import Mailbox
from agents.runtime.options import AgentOptions
from world.runtime.wire import encode_state

DT_S = 0.2
T0 = 1000.0  # step 0's tick on the agent's clock


def test_each_tick_is_the_schedule_seen_through_the_fastest_delivery_so_far() -> None:
    ticks = TickSchedule(DT_S)
    delivery_s = [0.004, 0.030, 0.001, 0.050, 0.002]
    got = [ticks.tick(k, T0 + k * DT_S + d) for k, d in enumerate(delivery_s)]
    assert got[0] == pytest.approx(T0 + 0.004)
    assert got[1] == pytest.approx(T0 + DT_S + 0.004)  # not its own state's 30 ms
    assert got[3] == pytest.approx(T0 + 3 * DT_S + 0.001)  # not its own 50 ms
    assert got[4] == pytest.approx(T0 + 4 * DT_S + 0.001)
    assert all(tick >= T0 + k * DT_S for k, tick in enumerate(got))


def test_a_fast_delivery_is_forgotten_after_the_window_and_skipped_steps_keep_the_schedule() -> (
    None
):
    ticks = TickSchedule(DT_S, window=3)
    assert ticks.tick(0, T0) == pytest.approx(T0)
    for k in (1, 2):
        assert ticks.tick(k, T0 + k * DT_S + 0.010) == pytest.approx(T0 + k * DT_S)
    # The third later sighting pushes step 0's out: two hosts' clocks may drift apart.
    assert ticks.tick(3, T0 + 3 * DT_S + 0.010) == pytest.approx(T0 + 3 * DT_S + 0.010)
    # A robot that fell behind joins a later step: the schedule still holds.
    assert ticks.tick(9, T0 + 9 * DT_S + 0.020) == pytest.approx(T0 + 9 * DT_S + 0.010)
    assert TICK_WINDOW >= 3


def _state_arrives(mailbox: Mailbox, k: int, at_s: float, since_tick_s: float) -> None:
    payload = encode_state(k, 0, np.zeros(3), since_tick_s=since_tick_s)
    mailbox.handle(("timed", ("state", 0), (payload, at_s)))


def test_a_late_delivered_state_does_not_move_the_agents_deadline_past_the_worlds() -> None:
    options = AgentOptions(mode="realtime")
    mailbox = robot_0_mailbox(options)
    margin_s = options.margin_s
    # Step 0: the state left just after its tick and came quickly.
    _state_arrives(mailbox, 0, T0 + 0.001 + 0.002, since_tick_s=0.001)
    mailbox.begin_step()
    assert mailbox.deadline == pytest.approx(T0 + 0.002 + DT_S - margin_s)
    mailbox.next_step()
    # Step 1: its state came late (a starved callback thread): the deadline still follows the
    # schedule as step 0's quick delivery showed it.
    _state_arrives(mailbox, 1, T0 + DT_S + 0.001 + 0.040, since_tick_s=0.001)
    mailbox.begin_step()
    assert mailbox.deadline == pytest.approx(T0 + DT_S + 0.002 + DT_S - margin_s)
