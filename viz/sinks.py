"""One recording stream and one thread per sink, so that a stuck viewer never holds up the file.

A stream whose viewer never answers ends by blocking its log calls, so each sink has its own
stream, its own thread and its own bounded queue of steps: when a sink falls behind, its queue
drops steps (counted) and the other sinks are not affected.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import signal
import socket
import subprocess
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import rerun as rr

from viz.blueprint import default_blueprint
from viz.options import VizOptions
from viz.recording import FILE_SEND_INTERVAL_S, RunLogger, new_stream
from viz.static_scene import log_static
from world.model.scenario import Scenario
from world.model.steps import StepTelemetry

log = logging.getLogger("viz")

FILE_QUEUE_STEPS = 2_000
VIEWER_QUEUE_STEPS = 2_000
VIEWER_MEMORY_LIMIT = "25%"
# How long a viewer may take to accept connections, a spawned one included.
VIEWER_START_TIMEOUT_S = 5.0
WEB_SERVER_MEMORY_LIMIT = "512MiB"
_END = object()


@dataclass
class SinkStats:
    """What one sink did: steps handed to it, logged, dropped (queue full or sink failed), and
    its error if it failed; steps neither logged nor dropped were still queued at the end."""

    submitted: int = 0
    logged: int = 0
    dropped: int = 0
    error: str | None = None

    @property
    def unlogged(self) -> int:
        return self.submitted - self.logged - self.dropped


@dataclass
class Sink:
    """A name, a function that connects a fresh stream to its destination, and its role."""

    name: str
    connect: Callable[[rr.RecordingStream], None]
    is_file: bool = False
    stats: SinkStats = field(default_factory=SinkStats)


class SinkWorker:
    """Logs the run to one sink from its own thread; submit never blocks."""

    def __init__(
        self, sink: Sink, scenario: Scenario, stream: rr.RecordingStream, *, connected: bool
    ) -> None:
        self.sink = sink
        self.scenario = scenario
        self.stream = stream
        self.connected = connected
        size = FILE_QUEUE_STEPS if sink.is_file else VIEWER_QUEUE_STEPS
        self._queue: queue.Queue[object] = queue.Queue(maxsize=size)
        self._done = threading.Event()
        # Daemon: a viewer stream stuck in the SDK must not keep the process alive.
        self._thread = threading.Thread(target=self._run, name=f"viz-{sink.name}", daemon=True)
        self._thread.start()

    def submit(self, telemetry: StepTelemetry) -> None:
        self.sink.stats.submitted += 1
        try:
            self._queue.put_nowait(telemetry)
        except queue.Full:
            self.sink.stats.dropped += 1

    def has_room(self) -> bool:
        return not self._queue.full()

    def finish(self, timeout_s: float) -> bool:
        """Ask the thread to log what is queued and close; True once it has."""
        deadline = time.monotonic() + timeout_s
        while not self._done.is_set():
            try:
                self._queue.put(_END, timeout=0.05)
                break
            except queue.Full:
                if time.monotonic() > deadline:
                    return False
        self._thread.join(max(0.0, deadline - time.monotonic()))
        return self._done.is_set()

    def _run(self) -> None:
        stats = self.sink.stats
        stream = self.stream
        try:
            if not self.connected:
                self.sink.connect(stream)
            logger = RunLogger(stream, self.scenario)
            if self.sink.is_file:
                logger.send_interval_s = FILE_SEND_INTERVAL_S
            log_static(stream, self.scenario)
            while True:
                try:
                    item = self._queue.get(timeout=logger.send_interval_s)
                except queue.Empty:
                    logger.flush()  # no new step for a while: send what is buffered
                    continue
                if item is _END:
                    break
                assert isinstance(item, StepTelemetry)  # only submit() puts, and only these
                logger.log_step(item)
                stats.logged += 1
            logger.flush()
        except Exception as exc:  # a sink that fails is reported once; the others go on
            if stats.error is None:
                stats.error = f"{type(exc).__name__}: {exc}"
                log.error("sink %s failed: %s", self.sink.name, stats.error)
            self._drain()
        finally:
            with contextlib.suppress(Exception):
                stream.flush(timeout_sec=10.0 if self.sink.is_file else 2.0)
            with contextlib.suppress(Exception):
                stream.disconnect()
            self._done.set()

    def _drain(self) -> None:
        """After a failure: keep taking (and dropping) steps until the end is asked for."""
        while (item := self._queue.get()) is not _END:
            del item
            self.sink.stats.dropped += 1


def _fail(exc: Exception) -> Callable[[rr.RecordingStream], None]:
    def connect(stream: rr.RecordingStream) -> None:
        raise exc

    return connect


def viewer_executable() -> str:
    """The viewer binary that ships with the SDK, else `rerun` on PATH."""
    try:
        import rerun_cli
    except ImportError:
        return "rerun"
    binary = Path(rerun_cli.__file__).with_name("rerun")
    return str(binary) if binary.exists() else "rerun"


@contextlib.contextmanager
def windowless_viewer(port: int, timeout_s: float = 30.0) -> Iterator[tuple[subprocess.Popen, str]]:
    """A Rerun gRPC server without a window (what a viewer listens with) on a loopback port,
    in its own process group, killed on exit: (process, its URL) once it accepts connections."""
    proc = subprocess.Popen(
        [viewer_executable(), "--serve-grpc", "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    try:
        wait_listening(url, timeout_s)
        yield proc, url
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


class ViewerUnreachableError(ConnectionError):
    """Nothing accepts connections at a viewer's address."""


def wait_listening(url: str, timeout_s: float) -> None:
    """Return once something accepts TCP connections at the URL's host and port.

    A gRPC stream towards an address where nothing listens blocks and then buffers until it
    blocks again: a viewer that is not there fails fast instead.
    """
    parts = urllib.parse.urlsplit(url.split("+", 1)[-1] if "+" in url else url)
    host, port = parts.hostname or "127.0.0.1", parts.port or 9876
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise ViewerUnreachableError(
                    f"no viewer listens at {host}:{port} after {timeout_s:g} s"
                ) from None
            time.sleep(0.1)


def start_viewer(port: int) -> None:
    """Start the native viewer on port, unless one listens there already.

    Not rr.spawn: while it waits for the viewer to bind, every other stream of the process
    waits with it, the file's included.
    The viewer runs in its own session, so that it outlives the run and Ctrl-C in the terminal.
    """
    with socket.socket() as sock:
        if sock.connect_ex(("127.0.0.1", port)) == 0:
            return
    subprocess.Popen(
        [
            viewer_executable(),
            *("--port", str(port), "--memory-limit", VIEWER_MEMORY_LIMIT),
            *("--hide-welcome-screen", "--expect-data-soon"),
        ],
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )


def web_viewer_url(grpc_url: str, web_port: int) -> str:
    """The page that opens the web viewer on the data of grpc_url."""
    host = urllib.parse.urlsplit(grpc_url.replace("rerun+http", "http", 1)).hostname
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"


def _print_now(text: str) -> None:
    print(text, flush=True)


def sinks_for(
    options: VizOptions, scenario: Scenario, *, on_url: Callable[[str], None] = _print_now
) -> list[Sink]:
    """The sinks the options ask for, each with the default blueprint."""
    blueprint = default_blueprint(scenario)
    sinks: list[Sink] = []
    if options.save is not None:
        path = options.save

        def save(stream: rr.RecordingStream) -> None:
            stream.save(path, default_blueprint=blueprint)

        sinks.append(Sink(f"file {path}", save, is_file=True))
    if options.viewer:
        port = options.grpc_port

        def spawn(stream: rr.RecordingStream) -> None:
            start_viewer(port)
            url = f"rerun+http://127.0.0.1:{port}/proxy"
            wait_listening(url, VIEWER_START_TIMEOUT_S)
            stream.connect_grpc(url, default_blueprint=blueprint)

        sinks.append(Sink("viewer", spawn))
    if options.connect_viewer is not None:
        url = options.connect_viewer

        def connect(stream: rr.RecordingStream) -> None:
            wait_listening(url, VIEWER_START_TIMEOUT_S)
            stream.connect_grpc(url, default_blueprint=blueprint)

        sinks.append(Sink(f"viewer {url}", connect))
    if options.serve_web:
        grpc_port, web_port = options.grpc_port, options.web_port

        def serve(stream: rr.RecordingStream) -> None:
            grpc_url = stream.serve_grpc(
                grpc_port=grpc_port,
                default_blueprint=blueprint,
                server_memory_limit=WEB_SERVER_MEMORY_LIMIT,
            )
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_url)
            on_url(
                f"viz: web viewer at {web_viewer_url(grpc_url, web_port)}\n"
                f"viz: from another machine, forward ports {web_port} and {grpc_port} "
                f"(ssh -L {web_port}:localhost:{web_port} -L {grpc_port}:localhost:{grpc_port} "
                "HOST) and open the same address"
            )

        sinks.append(Sink("web viewer", serve))
    return sinks


class Pipeline:
    """Every sink of one run: submit each step once, then close."""

    def __init__(self, scenario: Scenario, sinks: list[Sink], recording_id: str) -> None:
        # Streams are made and files opened before any viewer thread starts: while a viewer is
        # being spawned the SDK makes every new stream wait.
        self.sinks = sorted(sinks, key=lambda s: not s.is_file)
        self.workers: list[SinkWorker] = []
        streams = [new_stream(recording_id, file=s.is_file) for s in self.sinks]
        for sink, stream in zip(self.sinks, streams, strict=True):
            connected = False
            if sink.is_file:
                try:
                    sink.connect(stream)
                    connected = True
                except Exception as exc:  # reported by the worker, which then only drains
                    sink.stats.error = f"{type(exc).__name__}: {exc}"
                    log.error("sink %s failed: %s", sink.name, sink.stats.error)
                    sink.connect = _fail(exc)
            self.workers.append(SinkWorker(sink, scenario, stream, connected=connected))

    def submit(self, telemetry: StepTelemetry) -> None:
        for worker in self.workers:
            worker.submit(telemetry)

    def wait_room(self, timeout_s: float) -> bool:
        """True when every file sink can take a step now; else waits timeout_s and says False."""
        if all(w.has_room() for w in self.workers if w.sink.is_file):
            return True
        time.sleep(timeout_s)
        return False

    def close(
        self, *, file_timeout_s: float = 60.0, viewer_timeout_s: float = 10.0
    ) -> tuple[bool, bool]:
        """Finish every sink (files get the longer timeout): whether every file closed in time,
        and whether every sink did. A viewer's timeout exceeds its flush (2 s) and the SDK's
        close of a connection that never opened (about 5 s, which records its error); a viewer
        killed mid-run may leave its stream stuck in the SDK, which costs the files nothing."""
        files, every = True, True
        for worker in sorted(self.workers, key=lambda w: not w.sink.is_file):
            timeout = file_timeout_s if worker.sink.is_file else viewer_timeout_s
            if not worker.finish(timeout):
                log.warning("sink %s did not finish within %g s", worker.sink.name, timeout)
                every = False
                if worker.sink.is_file:
                    files = False
        return files, every

    def stats(self) -> dict[str, SinkStats]:
        return {s.name: s.stats for s in self.sinks}
