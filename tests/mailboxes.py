"""Robot 0's Mailbox of the paper's ring, and bests numbered to find again: for the round tests."""

from __future__ import annotations

import logging
import time

import numpy as np

from agents.runtime.mailbox import Mailbox
from agents.runtime.options import AgentOptions
from world.model.scenario import Scenario
from world.model.scenario_file import default_scenario
from world.runtime.codec import DropCounter
from world.runtime.keys import KeySpace, new_run_id
from world.runtime.session import Inbox, Presence, StopFlag
from world.runtime.wire import encode_best

# A round budget long enough to tell a round that waited from one that did not.
BUDGET_S = 0.3


def robot_0_mailbox(options: AgentOptions, scenario: Scenario | None = None) -> Mailbox:
    """Robot 0's Mailbox of `scenario` (default: the paper's) on a run of its own, nothing
    received yet."""
    keys = KeySpace(new_run_id())
    return Mailbox(
        robot=0,
        scenario=scenario or default_scenario(),
        keys=keys,
        inbox=Inbox(),
        presence=Presence(keys),
        drops=DropCounter(logging.getLogger("test")),
        stop=StopFlag(),
        options=options,
    )


def mailbox_with_neighbours(options: AgentOptions) -> Mailbox:
    """Robot 0 of the paper's ring (neighbours 1 and 4, both alive) at step 0, not yet in a
    step (no deadline): its rounds wait only for their round budget."""
    mailbox = robot_0_mailbox(options)
    mailbox.presence.alive.update({1, 4})
    return mailbox


def plan_numbered(number: int, k: int = 0) -> np.ndarray:
    """A plan in the box that says which best it is: v = 0.01 * number + 0.001 * k."""
    plan = np.zeros((default_scenario().mpc.horizon_steps, 2))
    plan[:, 0] = 0.01 * number + 0.001 * k
    return plan


def deliver(mailbox: Mailbox, sender: int, number: int, k: int = 0) -> None:
    payload = encode_best(k, number, sender, plan_numbered(number, k))
    mailbox.handle(("data", ("best", sender), payload))


def timed_round(mailbox: Mailbox, number: int) -> tuple[float, np.ndarray]:
    """(seconds the round took, the speed each neighbour slot's plan starts with)."""
    exchange = mailbox.exchange(lambda number, plan: None)
    start = time.perf_counter()
    out = exchange(number, np.zeros((1, default_scenario().mpc.horizon_steps, 2)))
    return time.perf_counter() - start, out[0, :, 0, 0]
