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

from viz.options import VizOptions
from viz.pipe import write_frame
from world.model.scenario import Scenario
from world.model.steps import StepTelemetry
from world.runtime.served import encode_scenario
from world.runtime.spawn import child_environment
from world.runtime.telemetry import encode_telemetry

log = logging.getLogger("viz")
MAX_PENDING_STEPS = 2_000
_END = object()


class LoggerProcess:
    """The logger child of an in-process run; use as a context manager around the run.

    submit(telemetry) takes each step's StepTelemetry (run_inprocess's on_step observer); it
    never blocks.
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
        self.serve_web = options.serve_web
        self.dropped = 0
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

    def close(self, timeout_s: float = 60.0) -> int | None:
        """End the pipe and wait for the child to close its sinks; its exit code (None: killed).

        A child serving the web viewer keeps serving until Ctrl-C (or SIGTERM) after the run:
        it is waited for without a timeout, and Ctrl-C here ends it.
        """
        with contextlib.suppress(queue.Full):
            self._queue.put(_END, timeout=1.0)
        self._writer.join(timeout=5.0)
        if self._writer.is_alive() and self.process.stdin is not None:
            with contextlib.suppress(OSError):
                self.process.stdin.close()
        try:
            return self.process.wait(timeout=None if self.serve_web else timeout_s)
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
