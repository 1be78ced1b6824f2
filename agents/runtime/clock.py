"""The anytime clock of real time: when an agent stops its generations, and when it refines."""

from __future__ import annotations

import collections
import statistics
import time

import numpy as np

from agents.mpc.solver import Exchange

# A generation that would end past the deadline at this multiple of the slowest one is not
# started.
GENERATION_SAFETY = 1.5
# Realtime refinement (after the report at the safe stop): the final report should be at the
# world by its tick; one that is not is ignored (the first one was applied).
REFINE_MARGIN_S = 0.005
FINISH_WINDOW = 5  # steps over which the time to finish a step is remembered
# Steps over which the world's tick schedule is read from the states' arrivals (the fastest
# delivery among them); a window, not the whole run, so that two hosts' clocks drifting apart
# do not matter.
TICK_WINDOW = 10


class TickSchedule:
    """The world's ticks on this agent's clock. The world ticks at t0 + k dt; a state of step k
    says how long after its tick it left, so its arrival less that is the tick as seen here,
    late by the state's delivery, which a crowded machine stretches. Each such sighting gives
    t0, late by its own delivery; the earliest of the last TICK_WINDOW is the best, and never
    earlier than the true one (docs/decisions.md, "Deadlines from the world's schedule")."""

    def __init__(self, dt_s: float, window: int = TICK_WINDOW) -> None:
        self.dt_s = dt_s
        self._origins: collections.deque[float] = collections.deque(maxlen=window)

    def tick(self, k: int, seen_s: float) -> float:
        """Step k's tick, given the one its state's arrival gives (seen_s, perf_counter)."""
        self._origins.append(seen_s - k * self.dt_s)
        return min(self._origins) + k * self.dt_s


class GenerationClock:
    """The anytime stop: no generation starts that would not end, and leave time to finish the
    step, before the deadline. A generation's cost is the slowest of the step so far, with a
    safety factor (in refinement, its own pace: refine_pace_s); finishing (the final
    evaluation, encoding and sending the report) is the slowest of the last steps' finishes,
    which on a crowded machine is several milliseconds."""

    def __init__(self, finish_s: float = 0.0) -> None:
        self.deadline: float | None = None
        self.tick: float | None = None
        self.finish_s = finish_s
        self._finishes: list[float] = []
        self.last = 0.0
        self.slowest_s = 0.0
        self.stopped_at: float | None = None
        self.searched_s: list[float] = []  # the step's generations before its report, seconds
        self.refining = False
        self.typical_s = 0.0  # the median of searched_s, once refinement begins
        self.refine_slowest_s = 0.0  # the slowest refinement generation so far

    def begin(self, deadline: float | None, *, tick: float | None = None) -> None:
        """A step begins: its deadline, and the world's tick that ends it."""
        self.deadline = deadline
        self.tick = tick
        self.last = time.perf_counter()
        self.slowest_s = 0.0
        self.stopped_at = None
        self.searched_s = []
        self.refining = False
        self.refine_slowest_s = 0.0

    def timed(self, exchange: Exchange) -> Exchange:
        def timed_exchange(number: int, plans: np.ndarray) -> np.ndarray:
            out = exchange(number, plans)
            now = time.perf_counter()
            if number > 0:
                spent_s = now - self.last
                if self.refining:
                    self.refine_slowest_s = max(self.refine_slowest_s, spent_s)
                else:
                    self.slowest_s = max(self.slowest_s, spent_s)
                    self.searched_s.append(spent_s)
            self.last = now
            return out

        return timed_exchange

    def stop_early(self, generation: int) -> bool:
        if self.deadline is None:
            return False
        now = time.perf_counter()
        if now + GENERATION_SAFETY * self.slowest_s + self.finish_s > self.deadline:
            self.stopped_at = now
            return True
        return False

    def __call__(self, generation: int) -> bool:
        """The clock as the search's stop_early (with near_stop)."""
        return self.stop_early(generation)

    def near_stop(self, generations: int) -> bool:
        """Whether the stop comes within `generations` more generations at the slowest's pace."""
        if self.deadline is None:
            return False
        spare_s = (generations + GENERATION_SAFETY) * self.slowest_s + self.finish_s
        return time.perf_counter() + spare_s > self.deadline

    def can_refine(self) -> bool:
        """Time for one more generation, and a final report, before the tick, in a step after
        the agent's first: in its first no finish has been timed yet, for it or for the others
        (docs/decisions.md, "Refinement after the report"). A generation here is the step's
        slowest: fewer agents refine than refinement's own pace would let, so that those still
        before their reports keep their share of the cores."""
        return bool(self._finishes) and self._fits_before_tick(self.slowest_s)

    def resume(self) -> None:
        """Refinement begins: the first generation's time counts from now, not from the stop."""
        self.typical_s = self._typical_s()
        self.refining = True
        self.last = time.perf_counter()

    def _typical_s(self) -> float:
        """The step's median generation before its report (its slowest, when none was timed)."""
        return statistics.median(self.searched_s) if self.searched_s else self.slowest_s

    def refine_pace_s(self) -> float:
        """What a refinement generation is taken to cost: the slowest one so far, at least the
        step's median generation; not the search's slowest (a round that waited for a
        neighbour, or a preemption). A final report too late costs only the generations behind
        it: the first report stands (docs/decisions.md, "Refinement paced by its own
        generations")."""
        typical_s = self.typical_s if self.refining else self._typical_s()
        return max(self.refine_slowest_s, typical_s)

    def stop_refining(self, generation: int) -> bool:
        return not self._fits_before_tick(self.refine_pace_s())

    def _fits_before_tick(self, generation_s: float) -> bool:
        """A generation of generation_s (with the safety factor), the finish and
        REFINE_MARGIN_S, all before the tick."""
        if self.tick is None:
            return False
        spare_s = GENERATION_SAFETY * generation_s + self.finish_s + REFINE_MARGIN_S
        return time.perf_counter() + spare_s <= self.tick

    def reported(self) -> None:
        """The step's report is sent: learn how long finishing took (last FINISH_WINDOW)."""
        started = self.stopped_at if self.stopped_at is not None else self.last
        self._finishes = [*self._finishes[-(FINISH_WINDOW - 1) :], time.perf_counter() - started]
        self.finish_s = max(self._finishes)
