"""Log an in-process run without slowing it: a `python -m viz --stdin` child fed through a pipe.

The control loop only copies each step into a bounded queue (a full queue drops the step and
counts it); a writer thread encodes and writes it to the child, which runs every Rerun sink.
Rerun never runs in the control process, so a viewer that is missing, slow or killed cannot
block the loop or grow its memory. Closing the pipe ends the child: it logs what it has,
flushes and closes its sinks. The child runs in its own session and ignores SIGINT, so Ctrl-C
stops the run, not the logging; it finishes when this process closes the pipe, even if this
process dies.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import signal
import subprocess
import sys
import threading
from types import TracebackType
from typing import Protocol

import numpy as np

from viz.options import VizOptions
from viz.pipe import write_frame
from world.scenario import Scenario
from world.spawn import child_environment
from world.telemetry import StepTelemetry
from world.wire import encode_scenario, encode_telemetry

log = logging.getLogger("viz")
MAX_PENDING_STEPS = 2_000
_END = object()


class StepResultLike(Protocol):
    """What agents.ccpso.StepResult carries (viz does not import agents): arrays over robots."""

    plan: np.ndarray
    generations: np.ndarray
    repaired: np.ndarray
    terminal_residual: np.ndarray
    opening_residual: np.ndarray
    cost_history: np.ndarray


def telemetry_from_result(
    k: int, t_s: float, states: np.ndarray, result: StepResultLike, generations: int
) -> StepTelemetry:
    """Step k of an in-process run: states (M, 3) at t_k, and the step's solver result.

    cost_history is NaN-padded or cut to (M, generations), the record's width. In-process
    there are no deadlines, missing inputs or stale bests; compute time is not reported per
    robot to the observer, so it is zero here (the record has it).
    """
    robots = len(states)
    plan = np.array(result.plan, dtype=float)
    history = np.full((robots, generations), np.nan)
    width = min(generations, np.shape(result.cost_history)[1])
    history[:, :width] = np.asarray(result.cost_history, dtype=float)[:, :width]
    return StepTelemetry(
        k=k,
        t_s=t_s,
        states=np.array(states, dtype=float),
        inputs=plan[:, 0].copy(),
        plans=plan,
        repaired=np.array(result.repaired, dtype=bool),
        terminal_residual=np.array(result.terminal_residual, dtype=float),
        opening_residual=np.array(result.opening_residual, dtype=float),
        generations=np.array(result.generations, dtype=np.int64),
        cost_history=history,
        deadline_met=np.ones(robots, dtype=bool),
        input_missing=np.zeros(robots, dtype=bool),
        stale_bests=np.zeros(robots, dtype=np.int64),
        refined=np.zeros(robots, dtype=bool),
        compute_s=np.zeros(robots),
    )


class LoggerProcess:
    """The logger child of an in-process run; use as a context manager around the run.

    on_step(k, states_after, result) has the signature of agents.inprocess.run_inprocess's
    observer; submit(telemetry) takes a StepTelemetry directly. Neither ever blocks.
    """

    def __init__(
        self,
        scenario: Scenario,
        options: VizOptions,
        *,
        run_id: str = "inprocess",
        recording_id: str | None = None,
        max_pending_steps: int = MAX_PENDING_STEPS,
    ) -> None:
        self.scenario = scenario
        self.dropped = 0
        self._states = np.array(scenario.initial, dtype=float)
        self._queue: queue.Queue[object] = queue.Queue(maxsize=max_pending_steps)
        env = child_environment()
        argv = [sys.executable, "-m", "viz", "--stdin", "--run-id", run_id]
        if recording_id is not None:
            argv += ["--recording-id", recording_id]
        # Its own session: Ctrl-C in the terminal reaches this process, not the child, even
        # while the child is still importing; the child ends when the pipe closes.
        self.process = subprocess.Popen(
            argv + options.argv(),
            stdin=subprocess.PIPE,
            env=env,
            cwd=os.getcwd(),
            start_new_session=True,
        )
        self._header = encode_scenario(scenario, run_id)
        self._writer = threading.Thread(target=self._write, name="viz-pipe", daemon=True)
        self._writer.start()

    # -----------------------------------------------------------------------------------------
    def submit(self, telemetry: StepTelemetry) -> None:
        try:
            self._queue.put_nowait(telemetry)
        except queue.Full:
            self.dropped += 1

    def on_step(self, k: int, states_after: np.ndarray, result: StepResultLike) -> None:
        """The run_inprocess observer: step k's telemetry from the states before and the result."""
        t_s = k * self.scenario.run.dt_s
        generations = self.scenario.ccpso.generations
        self.submit(telemetry_from_result(k, t_s, self._states, result, generations))
        self._states = np.array(states_after, dtype=float)

    def close(self, timeout_s: float = 60.0) -> int | None:
        """End the pipe and wait for the child to close its sinks; its exit code (None: killed).

        A child serving the web viewer keeps serving until Ctrl-C (or SIGTERM) after the run.
        """
        with contextlib.suppress(queue.Full):
            self._queue.put(_END, timeout=1.0)
        self._writer.join(timeout=5.0)
        if self._writer.is_alive() and self.process.stdin is not None:
            with contextlib.suppress(OSError):
                self.process.stdin.close()
        try:
            return self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("the viz logger did not finish in %g s; stopping it", timeout_s)
        except KeyboardInterrupt:
            pass
        self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            return None

    def __enter__(self) -> LoggerProcess:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -----------------------------------------------------------------------------------------
    def _write(self) -> None:
        pipe = self.process.stdin
        assert pipe is not None  # Popen(stdin=PIPE)
        try:
            write_frame(pipe, self._header)
            while (item := self._queue.get()) is not _END:
                assert isinstance(item, StepTelemetry)  # only submit() puts, and only these
                write_frame(pipe, encode_telemetry(item))
                pipe.flush()
        except (BrokenPipeError, OSError, ValueError):
            # The child is gone: the run goes on, the remaining steps are counted as dropped.
            while self._queue.get() is not _END:
                self.dropped += 1
        finally:
            with contextlib.suppress(OSError, ValueError):
                pipe.close()
