"""Seeded fault injection: an agent's bests dropped or delayed, the scenario's [faults]."""

from __future__ import annotations

import contextlib
import threading

import numpy as np
import zenoh

from world.model.scenario import Scenario

FAULT_STREAM = 0xFA17  # spawn key of the fault-injection stream, beside the robot's own


class FaultyPublisher:
    """Publishes this robot's bests, dropping or delaying a seeded fraction of them (the
    scenario's [faults]); the counts go into every report."""

    def __init__(self, publisher: zenoh.Publisher, scenario: Scenario, robot: int) -> None:
        self.publisher = publisher
        self.faults = scenario.faults
        self.active = self.faults.drop_best_fraction + self.faults.delay_best_fraction > 0
        # Its own stream: the robot's optimiser stream is the same with or without faults.
        self.rng = np.random.default_rng(
            np.random.SeedSequence(scenario.run.seed, spawn_key=(robot, FAULT_STREAM))
        )
        self.drops = 0
        self.delays = 0
        self.timers: list[threading.Timer] = []

    def put(self, payload: bytes) -> None:
        if self.active:
            draw = self.rng.random()
            if draw < self.faults.drop_best_fraction:
                self.drops += 1
                return
            if draw < self.faults.drop_best_fraction + self.faults.delay_best_fraction:
                self.delays += 1
                timer = threading.Timer(self.faults.delay_s, self._late_put, (payload,))
                timer.daemon = True
                timer.start()
                self.timers = [t for t in self.timers if t.is_alive()] + [timer]
                return
        self.publisher.put(payload)

    def _late_put(self, payload: bytes) -> None:
        with contextlib.suppress(zenoh.ZError):
            self.publisher.put(payload)

    def close(self) -> None:
        for timer in self.timers:
            timer.cancel()
