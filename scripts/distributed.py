"""A distributed run from the launcher's side: start the world, the agents and the logger,
watch them, and end them.

`run_distributed` spawns `python -m world` and M `python -m agents` (each told only the run's
endpoint, id and its index), waits for their liveliness tokens, shows progress from the world's
telemetry, and prints the summary from the record the world wrote. SIGINT or SIGTERM stops
every process within 5 s (the world writes the record of the steps done); a process that dies
is named with its exit status and the launcher exits non-zero.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

import setproctitle
import zenoh

from scripts.cli import ProgressBar
from scripts.network import Network, launcher_session
from scripts.summary import files_lines, summary
from viz.options import VizOptions, logger_argv
from world.model.record import RunRecord
from world.model.scenario import Scenario
from world.runtime.cli import EXIT_FAILED, EXIT_OK, EXIT_STOPPED
from world.runtime.codec import WireError
from world.runtime.cores import agent_cores, describe_cores, pins_agents, usable_cpus
from world.runtime.host_cpu import read_process_cpu_s
from world.runtime.keys import KeySpace
from world.runtime.members import (
    VIEWER,
    WORLD,
)
from world.runtime.memory import Footprint, describe_footprints, read_footprint
from world.runtime.session import Presence, StopFlag
from world.runtime.spawn import child_environment, run_folder
from world.runtime.telemetry import decode_telemetry
from world.runtime.wire import Limits

# Children whose exit ends the run, whatever their code (the agents may die and be restarted).
WORLD_SIDE = frozenset({"world", "router"})
# SIGINT/SIGTERM to the launcher: every process gone within this, SIGKILL after it.
STOP_GRACE_S = 4.5
MAX_RESTARTS = 10
# Startup: imports, loading the compiled kernels and a warm-up step, per agent.
STARTUP_TIMEOUT_S = 60.0
STARTUP_PER_ROBOT_S = 3.0
# Before step 0 the world waits at most this long for the launcher to see every robot ready,
# and as long for the Rerun logger to subscribe.
OBSERVER_WAIT_S = 15.0
# After the run the logger gets this long to flush its sinks (it exits on its own).
VIZ_FLUSH_S = 20.0
# The agents' CPU time is counted at each of the last this many steps' telemetry.
AGENT_CPU_STEPS = 10


def compile_kernels(scenario: Scenario) -> None:
    """Compile the optimiser's numba kernels once, into their on-disk cache, before M agents
    would each compile them at once (on a fresh checkout that is tens of CPU seconds each),
    then load them here, so that the agents forked from this process share them. A compile
    runs in a forked child: the compiler's heap would otherwise stay in this process and in
    every agent forked from it (docs/decisions.md, "Agents forked from the launcher")."""
    from agents.runtime.agent import warm_up

    start = time.perf_counter()
    if not _kernels_cached():
        _warm_up_in_child(scenario)
    warm_up(scenario, 0)
    if time.perf_counter() - start > 2.0:
        print(
            f"compiled the kernels in {time.perf_counter() - start:.1f} s (once)", file=sys.stderr
        )


def _kernels_cached() -> bool:
    """Whether numba's on-disk cache holds the generation kernel of this source. A numba whose
    cache looks otherwise counts as cached: the kernels then compile in this process."""
    from agents.mpc.kernels import generation_batch

    try:
        return bool(generation_batch._cache._cache_file._load_index())
    except (AttributeError, OSError):
        return True


def _warm_up_in_child(scenario: Scenario) -> None:
    """Run an agent's warm-up (which compiles into the cache) in a forked child and wait for
    it; should it fail, the warm-up here compiles and reports the error."""
    from agents.runtime.agent import warm_up

    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        code = EXIT_FAILED
        try:
            warm_up(scenario, 0)
            code = EXIT_OK
        finally:
            os._exit(code)
    os.waitpid(pid, 0)


class ForkedAgent:
    """An agent forked from the launcher, with the part of `subprocess.Popen`'s interface that
    `Children` uses."""

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid, self.args = pid, args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.perf_counter() + timeout
        while self.poll() is None:
            if deadline is not None and time.perf_counter() > deadline:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            time.sleep(0.01)
        return self.returncode  # type: ignore[return-value]

    def send_signal(self, signum: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, signum)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _forked_agent(argv: list[str]) -> int:
    """A forked child's life as `python -m agents *argv`: the launcher's signal handlers,
    stdin and logging undone, its command line shown as the agent's."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_DFL)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    setproctitle.setproctitle(" ".join([sys.executable, "-m", "agents", *argv]))
    logging.root.handlers.clear()
    from agents.__main__ import main

    return main(argv)


class Children:
    """The run's processes by name: the world, the router and the logger started fresh; the
    agents forked from this process before it opens any Zenoh session, so they share its
    imports and loaded kernels (a restarted agent starts fresh)."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.commands: dict[str, tuple[str, list[str]]] = {}
        self.env = child_environment()

    def start(self, name: str, module: str, options: list[str], *, quiet: bool = False) -> None:
        """quiet: the child's stdout is dropped (the world's and the router's lines are for
        hand-run hosts; the launcher prints its own)."""
        self.commands[name] = (module, options)
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", module, *options],
            env=self.env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL if quiet else None,
        )

    def fork_agent(self, name: str, options: list[str]) -> None:
        """Agent `name` as `python -m agents *options`, forked (docs/decisions.md, "Agents
        forked from the launcher"). Only before this process opens a Zenoh session."""
        self.commands[name] = ("agents", options)
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the child never returns into the launcher's code
            code = EXIT_FAILED
            try:
                code = _forked_agent(options)
            except SystemExit as exc:  # argparse's exit on bad flags
                code = exc.code if isinstance(exc.code, int) else EXIT_FAILED
            except BaseException:
                traceback.print_exc()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        self.procs[name] = ForkedAgent(pid, [sys.executable, "-m", "agents", *options])

    def exited(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def describe(self, name: str) -> str:
        proc = self.procs[name]
        code = proc.returncode
        if code is not None and code < 0:
            return f"{name} (pid {proc.pid}) was killed by {signal.Signals(-code).name}"
        return f"{name} (pid {proc.pid}) exited with status {code}"

    def stop(self, grace_s: float) -> None:
        """SIGTERM to every live process, SIGKILL to any still there after grace_s."""
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                proc.send_signal(signal.SIGCONT)  # a frozen process handles it too
        deadline = time.perf_counter() + grace_s
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.0, deadline - time.perf_counter()))
        for name, proc in self.procs.items():
            if proc.poll() is None:
                print(f"error: {name} (pid {proc.pid}) did not stop; killed", file=sys.stderr)
                proc.kill()
                proc.wait()


def run_distributed(
    scenario: Scenario,
    keys: KeySpace,
    network: Network,
    out: Path,
    startup_timeout_s: float,
    *,
    world_options: list[str] | None = None,
    agent_options: list[str] | None = None,
    restart: bool = False,
    viz: VizOptions | None = None,
    mode: str = "lockstep",
    pin: str = "auto",
) -> int:
    """Start the run's processes, watch them to the end, stop them; the exit code.
    pin: --pin (pins_agents): each agent on one core, neighbours together, when agents
    outnumber the cores."""
    compile_kernels(scenario)
    stop = StopFlag().install()
    children = Children()
    logger: subprocess.Popen[bytes] | None = None
    with run_folder("run") as tmp:
        scenario_file = Path(tmp) / "scenario.json"
        scenario_file.write_text(scenario.to_json())
        common = ["--run-id", keys.run_id, "--prefix", keys.prefix]
        common += ["--startup-timeout", f"{startup_timeout_s:g}"]
        recording = viz is not None and viz.enabled
        if network.router_listen is not None:  # the secure run's router, before its members
            children.start("router", "world.router", network.router_argv(), quiet=True)
        world = [*common, "--scenario", str(scenario_file), "--out", str(out), *network.world]
        world += network.member_argv(WORLD)
        world += [*(world_options or []), "--wait-launcher", f"{OBSERVER_WAIT_S:g}"]
        world += ["--wait-viz", f"{OBSERVER_WAIT_S:g}"] if recording else []
        children.start("world", "world", world, quiet=True)
        if recording:
            logger = _start_logger(viz, keys, network, scenario_file, children.env)
        cores: list[int | None] = [None] * scenario.robot_count
        if pins_agents(pin, mode=mode, peer_mesh=network.mode == "peer"):
            cores = agent_cores(scenario.robot_count, usable_cpus())
        links = network.agent_links(scenario.robot_count, tmp)
        for j, core in enumerate(cores):
            agent = [*common, "--robot", str(j), *(agent_options or [])]
            agent += network.agent_argv(j, links, scenario.neighbors[j])
            agent += ["--cpus", str(core)] if core is not None else []
            children.fork_agent(f"agent {j}", agent)
        supervisor = Supervisor(
            scenario,
            keys,
            children,
            stop,
            startup_timeout_s=startup_timeout_s,
            restart=restart,
            cores=describe_cores(cores),
        )
        try:
            return supervisor.watch(network, out, mode)
        finally:
            children.stop(STOP_GRACE_S)
            if logger is not None:
                _finish_logger(logger, viz, stop)


def _start_logger(
    viz: VizOptions, keys: KeySpace, network: Network, scenario_file: Path, env: dict[str, str]
) -> subprocess.Popen[bytes]:
    """The Rerun logger: not one of the run's must-succeed children (a logger that fails costs
    the recording, never the run)."""
    argv = logger_argv(
        viz,
        run_id=keys.run_id,
        prefix=keys.prefix,
        network=[*network.agent, *network.member_argv(VIEWER)],
        scenario_file=scenario_file,
        owner=os.getpid(),
    )
    return subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, start_new_session=True)


def _finish_logger(logger: subprocess.Popen[bytes], viz: VizOptions | None, stop: StopFlag) -> None:
    """Let the logger flush (it leaves after the last step or when the world's token goes).

    A logger serving the web viewer serves on until Ctrl-C or SIGTERM.
    """
    if viz is not None and viz.serve_web and not stop:
        print("serving the web viewer until Ctrl-C", file=sys.stderr)
        while logger.poll() is None and not stop:
            time.sleep(0.2)
    stopped = bool(stop)
    if stopped:
        logger.send_signal(signal.SIGTERM)  # it closes every sink: the .rrd stays valid
    try:
        code = logger.wait(timeout=STOP_GRACE_S if stopped else VIZ_FLUSH_S)
    except subprocess.TimeoutExpired:
        logger.send_signal(signal.SIGTERM)
        try:
            code = logger.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            logger.kill()
            code = logger.wait()
    if code not in (EXIT_OK, EXIT_STOPPED):
        print(f"warning: the Rerun logger exited with status {code}", file=sys.stderr)
    elif viz is not None and viz.save is not None:
        print("\n".join(files_lines(Path(), viz.save)[1:]))


class Supervisor:
    """Watches a started run: readiness, progress, agents that die (restarted or lost), the
    world's end; `watch` returns the exit code."""

    def __init__(
        self,
        scenario: Scenario,
        keys: KeySpace,
        children: Children,
        stop: StopFlag,
        *,
        startup_timeout_s: float,
        restart: bool,
        cores: str | None = None,
    ) -> None:
        self.scenario, self.keys, self.children, self.stop = scenario, keys, children, stop
        self.startup_timeout_s, self.restart = startup_timeout_s, restart
        self.cores = cores  # which agents run on which core, for the summary
        self.start = time.perf_counter()
        self.started_at = time.time()  # a record file older than this is not this run's
        self.deadline = self.start + startup_timeout_s
        self.lost: dict[str, str] = {}  # agents that died during the run, and how
        self.restarts = 0
        self.ready_at: float | None = None
        self.agent_memory: list[Footprint] = []  # each agent's, when all were ready
        self.agent_cpu_at_ready: dict[str, tuple[int, float]] = {}  # name -> (pid, CPU s)
        # (the agents' CPU seconds from ready to the telemetry of step k, k): None until then
        self.agents_cpu: tuple[float, int] | None = None
        self.session: zenoh.Session | None = None
        self.entities: list = []  # what the session declared, undeclared before it closes
        self.events: queue.SimpleQueue[tuple[str, object, object]] = queue.SimpleQueue()
        self.presence = Presence(keys)
        self.robots = set(range(scenario.robot_count))
        self.limits = Limits.of(scenario)
        self.progress = ProgressBar(scenario.step_count, "steps")

    def watch(self, network: Network, out: Path, mode: str) -> int:
        with launcher_session(network, self.children, self.stop, self.deadline) as session:
            self.session = session
            self.entities = self._subscribe(session) if session is not None else []
            try:
                code = self._until_the_world_ends(out)
                if code == EXIT_STOPPED:
                    # Stop the children before this session closes: closing it first waits on
                    # links to peers that are frozen or leaving.
                    self.progress.close()
                    return _stopped(self.children, out, self.stop, self.started_at)
            finally:
                for entity in self.entities:
                    entity.undeclare()
        end = time.perf_counter()
        self.progress.close()
        if code is not None:
            return code
        return self._after_the_end(end, out, mode)

    def _subscribe(self, session: zenoh.Session) -> list:
        events, keys = self.events, self.keys
        return [
            session.liveliness().declare_subscriber(
                keys.presence(),
                lambda s: events.put(("presence", str(s.key_expr), s.kind == zenoh.SampleKind.PUT)),
                history=True,
            ),
            session.declare_subscriber(
                keys.telemetry(), lambda s: events.put(("telemetry", s.payload, None))
            ),
        ]

    def _until_the_world_ends(self, out: Path) -> int | None:
        """None once the world has exited 0; else the exit code to end the launch with."""
        while True:
            if self.stop:
                return EXIT_STOPPED
            exited = self.children.exited()
            if exited.get("world") == EXIT_OK:
                return None
            failed = [n for n, code in exited.items() if code != EXIT_OK or n in WORLD_SIDE]
            if self.ready_at is not None and not WORLD_SIDE & set(failed):
                self._agents_died(failed)  # the run goes on without them, or with new ones
                failed = []
            if failed:
                self.progress.close()
                code = _failed(self.children, failed)
                if "world" in failed and not _world_wrote_its_record(self.children):
                    print(_checkpoint_note(out, self.started_at), file=sys.stderr)
                return code
            if self.ready_at is None and time.perf_counter() > self.deadline:
                self.progress.close()
                print(
                    f"error: not ready after {self.startup_timeout_s:g} s (world token "
                    f"{'seen' if self.presence.world else 'missing'}, robots not ready: "
                    f"{sorted(self.robots - self.presence.ready)})",
                    file=sys.stderr,
                )
                return EXIT_FAILED
            self._next_event()

    def _agents_died(self, names: list[str]) -> None:
        children = self.children
        for name in names:
            print(f"\nwarning: {children.describe(name)}", file=sys.stderr)
            if self.restart and self.restarts < MAX_RESTARTS:
                children.start(name, *children.commands[name])
                self.restarts += 1
                print(f"restarted {name} (pid {children.procs[name].pid})", file=sys.stderr)
            else:
                self.lost[name] = children.describe(name)
                del children.procs[name]

    def _next_event(self) -> None:
        try:
            kind, a, b = self.events.get(timeout=0.05)
        except queue.Empty:
            return
        if kind == "presence":
            self.presence.update(str(a), bool(b))
            if self.ready_at is None and self.presence.world and self.robots <= self.presence.ready:
                self.ready_at = time.perf_counter()
                self.agent_memory = self._agent_memory()
                self.agent_cpu_at_ready = self._agent_cpu()
                if self.session is not None:  # the world holds step 0 until it sees this
                    token = self.session.liveliness().declare_token(self.keys.alive_launcher())
                    self.entities.append(token)
        else:
            with contextlib.suppress(WireError):
                k = decode_telemetry(a, limits=self.limits).k  # type: ignore[arg-type]
                self.progress.update(k + 1)
                # the last count taken while the same agents were all there stands: on a busy
                # machine they may have left before the last steps' telemetry is read
                if k >= self.scenario.step_count - AGENT_CPU_STEPS:
                    self._count_agent_cpu(k)

    def _agents(self) -> list[tuple[str, int]]:
        """(name, pid) of each agent process the run holds now."""
        return [(n, p.pid) for n, p in self.children.procs.items() if n.startswith("agent ")]

    def _agent_cpu(self) -> dict[str, tuple[int, float]]:
        """Each live agent's (pid, CPU seconds so far), where /proc can say."""
        found = {}
        for name, pid in self._agents():
            cpu_s = read_process_cpu_s(pid)
            if cpu_s is not None:
                found[name] = (pid, cpu_s)
        return found

    def _count_agent_cpu(self, k: int) -> None:
        """The agents' CPU time since ready, to the telemetry of step k: only when the same
        processes were measured at both ends (none restarted, lost or unreadable)."""
        now, before = self._agent_cpu(), self.agent_cpu_at_ready
        same = now.keys() == before.keys() and all(now[n][0] == before[n][0] for n in now)
        if before and same:
            spent_s = sum(cpu_s for _, cpu_s in now.values())
            spent_s -= sum(cpu_s for _, cpu_s in before.values())
            self.agents_cpu = (spent_s, k)

    def _agent_memory(self) -> list[Footprint]:
        """Each live agent's memory now (none where /proc cannot say)."""
        found = []
        for _, pid in self._agents():
            footprint = read_footprint(pid)
            if footprint is not None:
                found.append(footprint)
        return found

    def _after_the_end(self, end: float, out: Path, mode: str) -> int:
        children = self.children
        router = children.procs.pop("router", None)
        if router is not None:  # the run's router serves until its run has ended
            router.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                router.wait(timeout=STOP_GRACE_S)
            if router.poll() is None:
                router.kill()
        # The agents leave on the world's last states, before the world exits.
        for proc in children.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.0, end + STOP_GRACE_S - time.perf_counter()))
        exited = children.exited()
        failed = [n for n in children.procs if n in exited and exited[n] != EXIT_OK]
        if failed:
            return _failed(children, failed)
        lingering = [n for n in children.procs if n not in exited]
        if lingering:
            # The world applied every step and wrote the record: an agent that missed the end
            # (e.g. still catching up after a restart on a loaded machine) is stopped, not failed.
            children.stop(STOP_GRACE_S)
            for name in lingering:
                print(f"warning: {name} had not left after the last step; stopped", file=sys.stderr)
        record = RunRecord.load(out)
        ready_at = self.ready_at if self.ready_at is not None else self.start
        print(
            summary(
                self.scenario,
                record,
                end - ready_at,
                mode=mode,
                startup_s=ready_at - self.start,
                restarts=self.restarts,
                memory=describe_footprints(self.agent_memory),
                cores=self.cores,
                agents_cpu=self.agents_cpu,
            )
        )
        for description in self.lost.values():  # the run completed without these controllers
            print(
                f"error: {description}; its robot followed its last plan, then stopped",
                file=sys.stderr,
            )
        print(f"run id        {self.keys.run_id}")
        print("\n".join(files_lines(out)))
        return EXIT_FAILED if self.lost else EXIT_OK


def _failed(children: Children, failed: list[str]) -> int:
    # A process killed by a signal is the likeliest cause; the others followed it.
    failed.sort(key=lambda n: (children.procs[n].returncode or 0) >= 0)
    for name in failed:
        if children.procs[name].poll() is None:
            print(f"error: {name} (pid {children.procs[name].pid}) did not exit", file=sys.stderr)
        else:
            print(f"error: {children.describe(name)}", file=sys.stderr)
    return EXIT_FAILED


def _stopped(children: Children, out: Path, stop: StopFlag, started_at: float) -> int:
    children.stop(STOP_GRACE_S)
    name = signal.Signals(stop.signal or signal.SIGINT).name
    if _world_wrote_its_record(children):
        steps = len(RunRecord.load(out).inputs)
        print(f"stopped by {name}: record of {steps} steps in {out}", file=sys.stderr)
    else:
        note = _checkpoint_note(out, started_at)
        print(f"stopped by {name}: {children.describe('world')}; {note}", file=sys.stderr)
    return EXIT_STOPPED


def _world_wrote_its_record(children: Children) -> bool:
    """The world exited with one of its own codes: it wrote its record as it ended."""
    return children.procs["world"].returncode in (EXIT_OK, EXIT_STOPPED, EXIT_FAILED)


def _checkpoint_note(out: Path, started_at: float) -> str:
    """What a world that ended without writing its record left: its last checkpoint, if it
    wrote one in this run."""
    try:
        fresh = out.stat().st_mtime >= started_at
        steps = len(RunRecord.load(out).inputs) if fresh else None
    except (OSError, ValueError):
        steps = None
    if steps is None:
        return "no record (the world wrote no checkpoint in this run)"
    return f"the world's last checkpoint, {steps} steps, is in {out} (marked incomplete)"
