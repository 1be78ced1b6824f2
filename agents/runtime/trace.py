"""Where an agent's rounds go, when asked: timestamps of each round's parts, saved at the end.

Off unless the environment names a folder (`CCMPC_ROUND_TRACE`, set by `scripts.bench_floor`);
then the agent writes `agent-J.npz` there when its run ends. It only reads clocks, so a traced
run's record is the untraced one's. All times are `time.perf_counter()`, one clock for every
process of the machine, so a best's put in one agent and its arrival in another compare.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

TRACE_ENV = "CCMPC_ROUND_TRACE"

# One row per round (exchange call): step, number, and its times.
ROUND_FIELDS = (
    "k",
    "number",
    "entered",  # the generation is done: the exchange is called
    "encoded",  # the best is encoded, its put begins
    "put",  # the put returned
    "left",  # the neighbours' bests are in hand
    "waited_s",  # blocked in the inbox, waiting for an event
    "best_s",  # decoding, checking and filing bests
    "other_s",  # handling other events (states, presence)
)
# One row per best taken: step, number, sender, when it arrived (its callback ran, or the main
# thread took it from a channel).
RECEIPT_FIELDS = ("k", "number", "sender", "received")


class RoundTrace:
    """The rows of one agent's rounds and receipts, kept in lists until `save`."""

    def __init__(self, folder: Path, robot: int) -> None:
        self.path = folder / f"agent-{robot}.npz"
        self.rounds: list[tuple[float, ...]] = []
        self.receipts: list[tuple[float, ...]] = []
        self.waited_s = self.best_s = self.other_s = 0.0

    def begin(self) -> None:
        """A round begins: the waits and handling before it (between steps) are not its."""
        self.waited_s = self.best_s = self.other_s = 0.0

    def round(self, k: int, number: int, entered: float, encoded: float, put: float) -> None:
        """A round ends now: its row, with the wait and handling time gathered since it
        began."""
        now = time.perf_counter()
        row = (k, number, entered, encoded, put, now, self.waited_s, self.best_s, self.other_s)
        self.rounds.append(row)

    def save(self) -> None:
        np.savez(
            self.path,
            rounds=np.array(self.rounds, dtype=float).reshape(-1, len(ROUND_FIELDS)),
            receipts=np.array(self.receipts, dtype=float).reshape(-1, len(RECEIPT_FIELDS)),
        )


def round_trace(robot: int) -> RoundTrace | None:
    """A trace for this agent if the environment asks for one, else None."""
    folder = os.environ.get(TRACE_ENV)
    return RoundTrace(Path(folder), robot) if folder else None
