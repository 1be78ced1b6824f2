"""Lockstep rounds that a forged or lost best cannot hang: bests ahead kept, a second one an
alarm, every wait bounded."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from mailboxes import deliver, mailbox_with_neighbours, plan_numbered

from agents.runtime.mailbox import ResyncError
from agents.runtime.options import AgentOptions
from world.runtime.session import RunFailedError

LOCKSTEP = AgentOptions()  # exact rounds, no round budget


def test_a_best_two_numbers_ahead_is_kept_for_its_round() -> None:
    """A neighbour pushed two rounds ahead (a forged best let it skip a wait) still has its
    bests taken: its bests 0, 1 and 2 all come before round 0 (the window was number, number
    + 1: best 2 was dropped, and round 2 waited for it for good)."""
    mailbox = mailbox_with_neighbours(LOCKSTEP)
    for number in range(3):
        deliver(mailbox, 1, number)
    assert mailbox.drops.total == 0
    exchange = mailbox.exchange(lambda number, plan: None)
    own = np.zeros((1, 10, 2))
    for number in range(3):
        deliver(mailbox, 4, number)
        plans = exchange(number, own)
        assert plans[0, 0, 0, 0] == plan_numbered(number)[0, 0]
    assert mailbox.drops.total == 0 and mailbox.stale == 0


@pytest.mark.parametrize("taken_first", [False, True])
def test_a_second_best_of_one_number_fails_a_lockstep_run_naming_the_key(
    taken_first: bool,
) -> None:
    """Robot 1's best 1 twice (another process on its key), whether or not the first was
    already used by a round: the agent fails, naming the key, instead of going on."""
    mailbox = mailbox_with_neighbours(LOCKSTEP)
    exchange = mailbox.exchange(lambda number, plan: None)
    for number in (0, 1):
        deliver(mailbox, 1, number)
        deliver(mailbox, 4, number)
    exchange(0, np.zeros((1, 10, 2)))
    if taken_first:
        exchange(1, np.zeros((1, 10, 2)))
    with pytest.raises(RunFailedError, match=r"second best of number 1 .*/robot/1/best"):
        deliver(mailbox, 1, 1)


def test_a_round_that_nothing_reaches_fails_after_the_stall_alarm() -> None:
    mailbox = mailbox_with_neighbours(LOCKSTEP)
    mailbox.stall_alarm_s = 0.05
    deliver(mailbox, 4, 0)
    exchange = mailbox.exchange(lambda number, plan: None)
    with pytest.raises(RunFailedError, match=r"robot 1's best 0 \(its newest: -1\)"):
        exchange(0, np.zeros((1, 10, 2)))


def test_a_round_fails_once_the_world_has_been_gone_its_grace() -> None:
    """An exact round does not wait for the stall alarm when the world left: it fails after
    the world's grace, naming that."""
    mailbox = mailbox_with_neighbours(dataclasses.replace(LOCKSTEP, world_grace_s=0.01))
    mailbox.stall_alarm_s = 5.0
    mailbox.world_gone_at = time.perf_counter() - 1.0
    exchange = mailbox.exchange(lambda number, plan: None)
    with pytest.raises(RunFailedError, match="the world left the run during step 0"):
        exchange(0, np.zeros((1, 10, 2)))


def test_a_later_state_of_this_robot_abandons_the_round() -> None:
    """This robot's state of a later step came mid-step (it froze and the world went on): the
    round is abandoned for the newest step instead of waiting for bests that never come."""
    mailbox = mailbox_with_neighbours(LOCKSTEP)
    mailbox.stall_alarm_s = 5.0
    mailbox.in_step, mailbox.newest_own_step = True, 1
    exchange = mailbox.exchange(lambda number, plan: None)
    with pytest.raises(ResyncError):
        exchange(0, np.zeros((1, 10, 2)))
