"""Run a formation scenario: a world and one agent process per robot over Zenoh, or in-process.

`--transport zenoh` (default) spawns `python -m world` and M `python -m agents` processes,
waits for their liveliness tokens, shows progress from the world's telemetry, and prints the
summary from the record the world wrote. SIGINT or SIGTERM stops every process within 5 s
(the world writes the record of the steps done); a process that dies is named with its exit
status and the launcher exits non-zero. `--transport inproc` runs all robots in this process.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from scripts.cli import (
    ProgressBar,
    add_scenario_arguments,
    check_writable_folder,
    fail,
    scenario_from_args,
)
from viz.options import VizOptions, VizOptionsError, add_viz_arguments, logger_argv
from viz.options import viz_options_from_args as parse_viz_options
from world.model.record import RunRecord
from world.model.scenario import Scenario, ScenarioError, check_faults
from world.model.steps import StepTelemetry
from world.runtime.host_cpu import describe_shares, step_shares_percent
from world.runtime.options import add_run_option_arguments, run_options_from_args
from world.runtime.session import (
    DEFAULT_LEASE_S,
    DEFAULT_PREFIX,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_STOPPED,
    Presence,
    StopFlag,
    check_endpoint,
    check_lease,
    session_config,
)
from world.runtime.spawn import child_environment
from world.runtime.wire import KeySpace, Limits, WireError, decode_telemetry, new_run_id

# SIGINT/SIGTERM to the launcher: every process gone within this, SIGKILL after it.
STOP_GRACE_S = 4.5
MAX_RESTARTS = 10
# Startup: imports, loading the compiled kernels and a warm-up step cost each agent about
# 1.3 CPU-s, so 50 agents need about 35 s on two idle cores and longer on busy ones.
STARTUP_TIMEOUT_S = 60.0
# Peers link to every other peer (gossip): past this many agents, a run with no network
# option meets at a router instead (measured: 30 peers start and stop cleanly; of 40 and 50,
# some agents were not ready after 150 s, or did not stop within the grace).
PEER_MESH_MAX_ROBOTS = 24
STARTUP_PER_ROBOT_S = 3.0
# Before step 0 the world waits at most this long for the Rerun logger to subscribe.
VIZ_WAIT_S = 15.0
# After the run the logger gets this long to flush its sinks (it exits on its own).
VIZ_FLUSH_S = 20.0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m scripts.launch",
        description="Run the CCPSO-MPC formation controller on a scenario and write its record.",
    )
    add_scenario_arguments(parser)
    parser.add_argument(
        "--transport",
        choices=("zenoh", "inproc"),
        default="zenoh",
        help="zenoh: one process per robot and a world process; inproc: all in this process",
    )
    parser.add_argument("--out", type=Path, default=Path("run.npz"), help="run record (.npz)")
    add_viz_arguments(parser, default_save=None)
    group = parser.add_argument_group("distributed runs (--transport zenoh)")
    group.add_argument("--run-id", help="the run's id (default: a new unique one)")
    group.add_argument("--prefix", default=DEFAULT_PREFIX, help="key prefix (default: %(default)s)")
    where = group.add_mutually_exclusive_group()
    where.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help="peer mode on loopback (default): the world listens here (default: a free port)",
    )
    where.add_argument(
        "--connect", metavar="ENDPOINT", help="join the existing Zenoh router at ENDPOINT"
    )
    where.add_argument(
        "--router",
        metavar="ENDPOINT",
        help="the world opens a Zenoh router listening at ENDPOINT; all others join it",
    )
    group.add_argument(
        "--startup-timeout",
        type=float,
        help="seconds for every process to be ready (default: 60, or 3 per robot past 20: "
        "each agent process needs about 1.3 CPU-s to start)",
    )
    add_run_option_arguments(group)
    group.add_argument(
        "--lease",
        type=float,
        default=DEFAULT_LEASE_S,
        metavar="SECONDS",
        help="a silent (frozen) process counts as gone after this (default: %(default)s)",
    )
    group.add_argument(
        "--restart",
        action="store_true",
        help="restart an agent that dies; it rejoins at the world's current step",
    )
    faults = parser.add_argument_group("fault injection (override the scenario's [faults])")
    faults.add_argument("--drop-best", type=float, metavar="FRACTION", help="drop_best_fraction")
    faults.add_argument("--delay-best", type=float, metavar="FRACTION", help="delay_best_fraction")
    faults.add_argument("--delay-s", type=float, metavar="SECONDS", help="delay_s")
    return parser


def with_fault_args(scenario: Scenario, args: argparse.Namespace) -> Scenario:
    """The scenario with the launcher's fault flags applied (validated like a file's)."""
    changes = {
        key: value
        for key, value in (
            ("drop_best_fraction", args.drop_best),
            ("delay_best_fraction", args.delay_best),
            ("delay_s", args.delay_s),
        )
        if value is not None
    }
    if not changes:
        return scenario
    faults = dataclasses.replace(scenario.faults, **changes)
    try:
        check_faults(faults)
    except ScenarioError as exc:
        fail(str(exc))
    return dataclasses.replace(scenario, faults=faults)


def summary(scenario: Scenario, record: RunRecord, wall_s: float) -> str:
    """The one-screen summary printed at the end of a run."""
    sim_s = scenario.step_count * scenario.run.dt_s
    lines = [
        f"robots        {scenario.robot_count} ({scenario.mpc.optimizer}, "
        f"repair {'on' if scenario.ccpso.repair else 'off'}, seed {scenario.run.seed})",
        f"simulated     {sim_s:.1f} s in {scenario.step_count} steps of {scenario.run.dt_s} s",
        f"E_T           {float(record.E_T):.4f}",
        f"e(0)          {record.error[0]:.4f}",
        f"e(t_f)        {record.error[-1]:.4f}",
        f"max e(t), last 5 s  {record.error[-round(5 / scenario.run.dt_s) - 1 :].max():.4f}",
        f"plans repaired      {100 * record.repaired.mean():.1f} %",
        f"wall time     {wall_s:.2f} s (real-time factor {sim_s / wall_s:.2f}x)",
    ]
    return "\n".join(lines)


def _percent(fraction: float) -> str:
    """A percentage that reads 100 % only when it is (99.98 % is not rounded up)."""
    return "100 %" if fraction == 1.0 else f"{min(100 * fraction, 99.99):.2f} %"


def _slack_line(slack_s: np.ndarray) -> str:
    """How early the reports that came in time reached the world: what the margin left."""
    slack_s = slack_s[np.isfinite(slack_s)]
    if not slack_s.size:  # lockstep: no deadline
        return "input slack   - (no deadline, or no report in time)"
    low, median = 1000 * np.quantile(slack_s, [0.0, 0.5])
    return f"input slack   min {low:.1f} ms, median {median:.1f} ms before the tick"


def host_cpu_lines(record: RunRecord) -> list[str]:
    """How much of the machine's CPU time the hypervisor took and how much stayed idle (the
    same code reaches fewer generations on a robbed machine); with missed deadlines, the steal
    of the steps that missed one against that of the steps that met all."""
    lines = [
        f"host CPU      {describe_shares(step_shares_percent(record.cpu_stolen, record.cpu_idle))}"
    ]
    measured = np.isfinite(record.cpu_stolen)
    all_met = record.deadline_met.all(axis=1)
    missed_steps, met_steps = measured & ~all_met, measured & all_met
    if missed_steps.any():
        count = int(missed_steps.sum())
        met = f"{100 * record.cpu_stolen[met_steps].mean():.1f} %" if met_steps.any() else "-"
        lines.append(
            f"              {count} step{'s' if count > 1 else ''} with a missed deadline: "
            f"{100 * record.cpu_stolen[missed_steps].mean():.1f} % stolen, the other steps {met}"
        )
    return lines


def realtime_summary(record: RunRecord) -> str:
    """Deadlines and generations of a run (per robot-step), the fault counters."""
    gens = record.generations[~record.input_missing]
    lines = [
        f"deadlines met {int(record.deadline_met.sum()):,} of {record.deadline_met.size:,} "
        f"robot-steps ({_percent(record.deadline_met.mean())}), "
        f"inputs missing {int(record.input_missing.sum())}",
        f"generations   mean {gens.mean() if gens.size else 0:.1f}, "
        f"min {gens.min() if gens.size else 0} per robot-step",
        f"refined       {100 * record.refined.mean():.1f} % of robot-steps applied a "
        f"refinement of their first report; {int(record.refinement_late.sum())} came too late",
        f"stale bests   {int(record.stale_bests.sum())}, world tick late max "
        f"{1000 * float(record.tick_late_s.max(initial=0.0)):.1f} ms",
        _slack_line(record.input_slack_s),
        *host_cpu_lines(record),
        f"faults        {int(record.injected_drops.sum())} bests dropped, "
        f"{int(record.injected_delays.sum())} delayed; {int(record.dropped_messages)} "
        "bad or stale payloads ignored",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    scenario = with_fault_args(scenario_from_args(args), args)
    if not args.out.parent.exists():
        fail(f"--out: folder {str(args.out.parent)!r} does not exist")
    if args.out.is_dir():
        fail(f"--out: {str(args.out)!r} is a folder; give the record's file name")
    check_writable_folder(args.out.parent, "--out")
    try:
        viz = parse_viz_options(args)
    except VizOptionsError as exc:
        fail(str(exc))
    if args.transport == "inproc":
        return run_local(scenario, args.out, viz)
    if args.startup_timeout is None:
        args.startup_timeout = max(STARTUP_TIMEOUT_S, STARTUP_PER_ROBOT_S * scenario.robot_count)
    if not args.startup_timeout > 0:
        fail(f"--startup-timeout: must be > 0, got {args.startup_timeout}")
    try:
        options = run_options_from_args(args)
        keys = KeySpace(args.run_id or new_run_id(), args.prefix)
        network = Network.from_args(
            args, robots=scenario.robot_count, lease_s=check_lease(args.lease)
        )
    except WireError as exc:
        fail(str(exc))
    lease = ["--lease", f"{args.lease:g}"]
    world_argv = [*options.world_argv(), *lease]
    return run_distributed(
        scenario,
        keys,
        network,
        args.out,
        args.startup_timeout,
        world_options=world_argv,
        agent_options=lease,
        restart=args.restart,
        viz=viz,
    )


def run_local(scenario: Scenario, out: Path, viz: VizOptions | None = None) -> int:
    # Imported here: a distributed launcher needs none of the optimiser's compiled kernels.
    from agents.inprocess import run_inprocess
    from viz.live import LoggerProcess

    progress = ProgressBar(scenario.step_count, "steps")
    with contextlib.ExitStack() as stack:
        # The logger is a child process fed through a bounded queue: it never blocks the loop.
        logger = (
            stack.enter_context(LoggerProcess(scenario, viz))
            if viz is not None and viz.enabled
            else None
        )

        def on_step(telemetry: StepTelemetry) -> None:
            progress.update(telemetry.k + 1)
            if logger is not None:
                logger.submit(telemetry)

        start = time.perf_counter()
        try:
            record = run_inprocess(scenario, on_step=on_step)
        except KeyboardInterrupt:
            progress.close()
            print("interrupted (the recording keeps the steps done)", file=sys.stderr)
            return EXIT_STOPPED
        wall_s = time.perf_counter() - start
        progress.close()
    record.save(out)
    print(summary(scenario, record, wall_s))
    print(f"record        {out}")
    if viz is not None and viz.save is not None:
        print(f"recording     {viz.save}")
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
# Distributed runs


@dataclass(frozen=True)
class Network:
    """How the run's processes meet: their network options and the launcher's own session."""

    world: tuple[str, ...]
    agent: tuple[str, ...]
    mode: str
    endpoint: str
    lease_s: float = DEFAULT_LEASE_S

    @classmethod
    def from_args(
        cls, args: argparse.Namespace, *, robots: int, lease_s: float = DEFAULT_LEASE_S
    ) -> Network:
        """From --router, --connect or --listen; with none of them, a peer mesh on loopback, or
        past PEER_MESH_MAX_ROBOTS robots a router the world opens on loopback."""
        router = args.router
        no_network = args.router is None and args.connect is None and args.listen is None
        if no_network and robots > PEER_MESH_MAX_ROBOTS:
            router = f"tcp/127.0.0.1:{free_port()}"
            print(
                f"note: {robots} robots: every process joins a router at {router} (a peer "
                f"mesh of more than {PEER_MESH_MAX_ROBOTS} agents is slow to form and to close)",
                file=sys.stderr,
            )
        if router is not None:
            ep = check_endpoint(router)
            return cls(("--router", ep), ("--connect", ep), "client", ep, lease_s)
        if args.connect is not None:
            ep = check_endpoint(args.connect)
            return cls(("--connect", ep), ("--connect", ep), "client", ep, lease_s)
        ep = check_endpoint(args.listen or f"tcp/127.0.0.1:{free_port()}")
        return cls(("--listen", ep), ("--peer", ep), "peer", ep, lease_s)

    def launcher_config(self, connect_timeout_s: float) -> zenoh.Config:
        if self.mode == "client":
            return session_config(
                mode="client",
                connect=[self.endpoint],
                connect_timeout_s=connect_timeout_s,
                lease_s=self.lease_s,
            )
        return session_config(mode="peer", connect=[self.endpoint], lease_s=self.lease_s)


def compile_kernels(scenario: Scenario) -> None:
    """Compile the optimiser's numba kernels once, into their on-disk cache, before M agents
    would each compile them at once (on a fresh checkout that is tens of CPU seconds each)."""
    from agents.runtime.agent import warm_up

    start = time.perf_counter()
    warm_up(scenario, 0)
    if time.perf_counter() - start > 2.0:
        print(
            f"compiled the kernels in {time.perf_counter() - start:.1f} s (once)", file=sys.stderr
        )


def free_port() -> int:
    """A loopback TCP port free right now (the world binds it a moment later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Children:
    """The run's processes by name, started fresh (never forked from a Zenoh session)."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.commands: dict[str, tuple[str, list[str]]] = {}
        self.env = child_environment()

    def start(self, name: str, module: str, options: list[str]) -> None:
        self.commands[name] = (module, options)
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", module, *options], env=self.env, stdin=subprocess.DEVNULL
        )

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


@contextlib.contextmanager
def launcher_session(
    network: Network, children: Children, stop: StopFlag, deadline: float
) -> Iterator[zenoh.Session | None]:
    """The launcher's own session; None if a child died or a signal came first."""
    session = None
    while session is None:
        try:
            # Short tries, so that a dead child or a signal is noticed while a router comes up.
            session = zenoh.open(network.launcher_config(connect_timeout_s=0.5))
        except zenoh.ZError:
            if stop or children.exited() or time.perf_counter() > deadline:
                break
    try:
        yield session
    finally:
        if session is not None:
            session.close()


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
) -> int:
    compile_kernels(scenario)
    stop = StopFlag().install()
    children = Children()
    logger: subprocess.Popen[bytes] | None = None
    with tempfile.TemporaryDirectory(prefix="ccmpc-") as tmp:
        scenario_file = Path(tmp) / "scenario.json"
        scenario_file.write_text(scenario.to_json())
        common = ["--run-id", keys.run_id, "--prefix", keys.prefix]
        timeout = ["--startup-timeout", f"{startup_timeout_s:g}"]
        recording = viz is not None and viz.enabled
        children.start(
            "world",
            "world",
            [
                *common,
                *timeout,
                "--scenario",
                str(scenario_file),
                "--out",
                str(out),
                *network.world,
                *(world_options or []),
                *(["--wait-viz", f"{VIZ_WAIT_S:g}"] if recording else []),
            ],
        )
        if recording:
            # Not one of the run's must-succeed children: a logger that fails costs the
            # recording, never the run.
            logger = subprocess.Popen(
                logger_argv(
                    viz,
                    run_id=keys.run_id,
                    prefix=keys.prefix,
                    network=network.agent,
                    scenario_file=scenario_file,
                ),
                env=children.env,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        for j in range(scenario.robot_count):
            children.start(
                f"agent {j}",
                "agents",
                [*common, *timeout, "--robot", str(j), *network.agent, *(agent_options or [])],
            )
        try:
            return _supervise(
                scenario, keys, network, out, startup_timeout_s, children, stop, restart
            )
        finally:
            children.stop(STOP_GRACE_S)
            if logger is not None:
                _finish_logger(logger, viz, stop)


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
        print(f"recording     {viz.save}")


def _supervise(
    scenario: Scenario,
    keys: KeySpace,
    network: Network,
    out: Path,
    startup_timeout_s: float,
    children: Children,
    stop: StopFlag,
    restart: bool = False,
) -> int:
    start = time.perf_counter()
    lost: dict[str, str] = {}  # agents that died during the run, and how
    restarts = 0
    deadline = start + startup_timeout_s
    events: queue.SimpleQueue[tuple[str, object, object]] = queue.SimpleQueue()
    presence = Presence(keys)
    robots = set(range(scenario.robot_count))
    limits = Limits.of(scenario)
    progress = ProgressBar(scenario.step_count, "steps")
    ready_at: float | None = None
    with launcher_session(network, children, stop, deadline) as session:
        if session is not None:
            watch = session.liveliness().declare_subscriber(
                keys.presence(),
                lambda s: events.put(("presence", str(s.key_expr), s.kind == zenoh.SampleKind.PUT)),
                history=True,
            )
            telemetry = session.declare_subscriber(
                keys.telemetry(), lambda s: events.put(("telemetry", s.payload, None))
            )
        while True:
            if stop:
                progress.close()
                return _stopped(children, out, stop)
            exited = children.exited()
            if exited.get("world") == EXIT_OK:
                break
            failed = [n for n, code in exited.items() if code != EXIT_OK or n == "world"]
            if ready_at is not None and "world" not in failed:
                # The run goes on without a dead agent (its robot halts), or with a new one.
                for name in failed:
                    print(f"\nwarning: {children.describe(name)}", file=sys.stderr)
                    if restart and restarts < MAX_RESTARTS:
                        children.start(name, *children.commands[name])
                        restarts += 1
                        print(f"restarted {name} (pid {children.procs[name].pid})", file=sys.stderr)
                    else:
                        lost[name] = children.describe(name)
                        del children.procs[name]
                failed = []
            if failed:
                progress.close()
                return _failed(children, failed)
            if ready_at is None and time.perf_counter() > deadline:
                progress.close()
                print(
                    f"error: not ready after {startup_timeout_s:g} s (world token "
                    f"{'seen' if presence.world else 'missing'}, robots not ready: "
                    f"{sorted(robots - presence.ready)})",
                    file=sys.stderr,
                )
                return EXIT_FAILED
            try:
                kind, a, b = events.get(timeout=0.05)
            except queue.Empty:
                continue
            if kind == "presence":
                presence.update(str(a), bool(b))
                if ready_at is None and presence.world and robots <= presence.ready:
                    ready_at = time.perf_counter()
            else:
                with contextlib.suppress(WireError):
                    progress.update(decode_telemetry(a, limits=limits).k + 1)  # type: ignore[arg-type]
        if session is not None:
            watch.undeclare()
            telemetry.undeclare()
    end = time.perf_counter()
    progress.close()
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
    if lost:  # the run completed, without these robots' controllers
        print(summary(scenario, record, end - (ready_at if ready_at is not None else start)))
        for description in lost.values():
            print(
                f"error: {description}; its robot followed its last plan, then stopped",
                file=sys.stderr,
            )
        return EXIT_FAILED
    print(summary(scenario, record, end - (ready_at if ready_at is not None else start)))
    print(f"startup       {(ready_at or start) - start:.2f} s until every process was ready")
    print(realtime_summary(record))
    if restarts:
        print(f"restarts      {restarts}")
    print(f"run id        {keys.run_id}")
    print(f"record        {out}")
    return EXIT_OK


def _failed(children: Children, failed: list[str]) -> int:
    # A process killed by a signal is the likeliest cause; the others followed it.
    failed.sort(key=lambda n: (children.procs[n].returncode or 0) >= 0)
    for name in failed:
        if children.procs[name].poll() is None:
            print(f"error: {name} (pid {children.procs[name].pid}) did not exit", file=sys.stderr)
        else:
            print(f"error: {children.describe(name)}", file=sys.stderr)
    return EXIT_FAILED


def _stopped(children: Children, out: Path, stop: StopFlag) -> int:
    children.stop(STOP_GRACE_S)
    name = signal.Signals(stop.signal or signal.SIGINT).name
    world = children.procs["world"].returncode
    if world in (EXIT_OK, EXIT_STOPPED, EXIT_FAILED):  # the world wrote its record
        steps = len(RunRecord.load(out).inputs)
        print(f"stopped by {name}: record of {steps} steps in {out}", file=sys.stderr)
    else:
        print(f"stopped by {name}: {children.describe('world')}, no record", file=sys.stderr)
    return EXIT_STOPPED


if __name__ == "__main__":
    raise SystemExit(main())
