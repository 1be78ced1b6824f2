"""The logger process's body: its sinks, and the record and pipe sources."""

from __future__ import annotations

import argparse
import logging
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any, NoReturn

from viz.options import VizOptions
from viz.pipe import FrameError, read_frame
from viz.scene import TelemetryError, check_telemetry
from world.model.scenario import Scenario, ScenarioError
from world.model.scenario_file import load_scenario, scenario_from_json
from world.model.steps import StepTelemetry
from world.runtime.session import StopFlag
from world.runtime.spawn import process_running

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_STOPPED = 130
# After the world's token goes, telemetry still in flight is waited for this long.
DRAIN_S = 0.5

log = logging.getLogger("viz")


def fail(message: str) -> NoReturn:
    print(f"viz: error: {message}", file=sys.stderr)
    raise SystemExit(EXIT_BAD_INPUT)


# ---------------------------------------------------------------------------------------------
# Running the sinks


class Session:
    """The pipeline of one run, and how the run ended."""

    def __init__(self, scenario: Scenario, options: VizOptions, recording_id: str) -> None:
        from viz.sinks import Pipeline, sinks_for  # the Rerun SDK only once the options are good

        self.options = options
        sinks = sinks_for(options, scenario)
        self.pipeline = Pipeline(scenario, sinks, recording_id)
        self.scenario = scenario
        self.bad = 0
        names = ", ".join(s.name for s in sinks)
        print(f"viz: recording {recording_id}: logging to {names}", file=sys.stderr, flush=True)

    def submit(self, telemetry: StepTelemetry) -> None:
        try:
            check_telemetry(self.scenario, telemetry)
        except TelemetryError as exc:
            self.bad += 1
            if self.bad == 1:
                log.warning("dropped telemetry that does not fit the scenario: %s", exc)
            return
        self.pipeline.submit(telemetry)

    def finish(self, stop: StopFlag, code: int, owner: int | None = None) -> int:
        """Close the sinks, after serving the web viewer until Ctrl-C, or until the process
        `owner` is gone: a launcher's logger left behind would serve on, its ports held."""
        if self.options.serve_web and not stop:
            print(
                "viz: the run is over; still serving the web viewer until Ctrl-C", file=sys.stderr
            )
            stop.install()
            while not stop and (owner is None or process_running(owner)):
                time.sleep(0.1)
            if not stop:
                print(f"viz: process {owner}, this one's owner, is gone; stopping", file=sys.stderr)
        files_done, done = self.pipeline.close()
        for name, stats in self.pipeline.stats().items():
            line = f"viz: {name}: {stats.logged} steps logged, {stats.dropped} dropped"
            if stats.unlogged:
                line += f", {stats.unlogged} still queued when it was closed"
            print(line + (f", failed: {stats.error}" if stats.error else ""), file=sys.stderr)
        failed = any(s.error for s in self.pipeline.stats().values())
        if code == EXIT_OK and (failed or not files_done):
            code = EXIT_FAILED
        if not done:
            # A viewer stream stuck in the SDK would hang the interpreter's exit: the files are
            # closed, so leave without it.
            sys.stderr.flush()
            os._exit(code)
        return code


def replay(args: argparse.Namespace, options: VizOptions, stop: StopFlag) -> int:
    from world.model.record import RunRecord

    try:
        record = RunRecord.load(args.record)
        scenario = record.resolved_scenario()
    except (OSError, KeyError, ValueError) as exc:
        fail(f"--record: cannot read {str(args.record)!r}: {exc}")
    if str(record.incomplete):
        steps = f"{len(record.inputs)} of {scenario.step_count} steps"
        print(f"viz: the record is incomplete ({steps}): {record.incomplete}", file=sys.stderr)
    session = Session(scenario, options, args.recording_id or args.run_id or args.record.stem)
    for k in range(len(record.inputs)):
        if stop:
            break
        telemetry = record.telemetry(k)
        # A replay waits for a slow file rather than drop steps.
        while not session.pipeline.wait_room(timeout_s=0.1) and not stop:
            pass
        session.submit(telemetry)
    return session.finish(stop, EXIT_STOPPED if stop else EXIT_OK)


def from_pipe(args: argparse.Namespace, options: VizOptions, stop: StopFlag) -> int:
    from world.runtime.codec import WireError
    from world.runtime.served import decode_scenario
    from world.runtime.telemetry import decode_telemetry
    from world.runtime.wire import Limits

    run_id = args.run_id or "inprocess"
    owner = os.getppid()  # the process at the other end of stdin owns this one's lifetime
    frames: queue.SimpleQueue[bytes | Exception | None] = queue.SimpleQueue()

    # Unbuffered: a daemon thread blocked in a buffered read would abort the interpreter's exit
    # ("could not acquire lock for <stdin>") when a signal ends this process mid-stream.
    stdin = open(sys.stdin.fileno(), "rb", buffering=0, closefd=False)  # noqa: SIM115

    def read() -> None:
        try:
            while (frame := read_frame(stdin)) is not None:
                frames.put(frame)
            frames.put(None)
        except (FrameError, OSError) as exc:
            frames.put(exc)

    threading.Thread(target=read, name="viz-stdin", daemon=True).start()
    first = _next(frames, stop)
    if first is None or isinstance(first, Exception):
        print(f"viz: error: no scenario on stdin ({first or 'end of stream'})", file=sys.stderr)
        return EXIT_STOPPED if stop else EXIT_FAILED
    try:
        scenario = decode_scenario(first, run_id=run_id)
    except WireError as exc:
        print(f"viz: error: the first frame is not the run's scenario: {exc}", file=sys.stderr)
        return EXIT_FAILED
    limits = Limits.of(scenario)
    session = Session(scenario, options, args.recording_id or run_id)
    code = EXIT_OK
    while True:
        frame = _next(frames, stop)
        if stop:
            code = EXIT_STOPPED
            break
        if frame is None:
            break
        if isinstance(frame, Exception):
            log.warning("stdin: %s", frame)
            code = EXIT_FAILED
            break
        try:
            session.submit(decode_telemetry(frame, limits=limits))
        except WireError as exc:
            session.bad += 1
            if session.bad == 1:
                log.warning("dropped a bad telemetry frame: %s", exc)
    return session.finish(stop, code, owner)


def _next(frames: queue.SimpleQueue[Any], stop: StopFlag) -> Any:
    while not stop:
        try:
            return frames.get(timeout=0.1)
        except queue.Empty:
            continue
    return None


def read_scenario_file(path: Path) -> Scenario:
    try:
        if path.suffix == ".json":
            return scenario_from_json(path.read_text())
        return load_scenario(path)
    except (OSError, ScenarioError, ValueError) as exc:
        fail(f"--scenario: {exc}")
