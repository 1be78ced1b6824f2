"""Run a formation scenario: a world and one agent process per robot over Zenoh, or in-process.

`--transport zenoh` (default) runs the world and one agent process per robot
(scripts/distributed.py); `--transport inproc` runs all robots in this process. Both end with
the same summary (scripts/summary.py), whose lines fit the run's mode.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import time
from pathlib import Path

from scripts.cli import (
    ProgressBar,
    add_scenario_arguments,
    scenario_from_args,
)
from scripts.distributed import STARTUP_PER_ROBOT_S, STARTUP_TIMEOUT_S, run_distributed
from scripts.network import Network, prepare_credentials
from scripts.summary import files_lines, summary
from viz.options import VizOptions, VizOptionsError, add_viz_arguments
from viz.options import viz_options_from_args as parse_viz_options
from world.model.scenario import Scenario, ScenarioError, check_faults
from world.model.steps import StepTelemetry
from world.runtime.cli import (
    DEFAULT_LEASE_S,
    EXIT_OK,
    EXIT_STOPPED,
    add_checkpoint_argument,
    add_security_arguments,
    add_startup_timeout_argument,
    add_version_argument,
    check_checkpoint,
    check_lease,
    check_out_file,
    check_startup_timeout,
    fail,
)
from world.runtime.codec import WireError
from world.runtime.cores import PIN_CHOICES
from world.runtime.keys import DEFAULT_PREFIX, KeySpace, new_run_id
from world.runtime.options import add_run_option_arguments, run_options_from_args
from world.runtime.served import check_served_size
from world.runtime.spawn import run_folder


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m scripts.launch",
        description="Run the CCPSO-MPC formation controller on a scenario and write its record.",
    )
    add_scenario_arguments(parser)
    add_version_argument(parser)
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
        help="a secure run through a router listening at HOST:PORT of ENDPOINT (mutual TLS, "
        "passwords, default-deny access control; credentials generated into a temporary "
        "folder, or into --credentials DIR when DIR does not exist yet); all processes join it",
    )
    group.add_argument(
        "--insecure",
        action="store_true",
        help="with --router: an open run instead (the world opens a plain router: anyone who "
        "reaches it is a member; trusted networks only)",
    )
    add_startup_timeout_argument(
        group,
        default=None,
        what="every process to be ready",
        default_text=f"{STARTUP_TIMEOUT_S:g}, or {STARTUP_PER_ROBOT_S:g} per robot past "
        f"{STARTUP_TIMEOUT_S / STARTUP_PER_ROBOT_S:g}",
    )
    add_run_option_arguments(group)
    add_checkpoint_argument(group)
    group.add_argument(
        "--lease",
        type=float,
        default=DEFAULT_LEASE_S,
        metavar="SECONDS",
        help="a silent (frozen) process counts as gone after this (default: %(default)s)",
    )
    add_security_arguments(
        group,
        credentials_help="a prepared run's folder (python -m world.runtime.credentials "
        "prepare): each process gets its member's folder; needs --connect tls/HOST:PORT of the "
        "run's router (python -m world.router --credentials DIR/router)",
    )
    group.add_argument(
        "--restart",
        action="store_true",
        help="restart an agent that dies; it rejoins at the world's current step",
    )
    group.add_argument(
        "--pin",
        choices=PIN_CHOICES,
        default="auto",
        help="when agents outnumber the cores, run each on one core, neighbours together: "
        "auto (default) in a real-time run whose agents link directly (no router), always, "
        "or never (the OS places them)",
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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    scenario = with_fault_args(scenario_from_args(args), args)
    check_out_file(args.out)
    try:
        viz = parse_viz_options(args)
    except VizOptionsError as exc:
        fail(str(exc))
    if args.transport == "inproc":
        return run_local(scenario, args.out, viz)
    if args.startup_timeout is None:
        args.startup_timeout = max(STARTUP_TIMEOUT_S, STARTUP_PER_ROBOT_S * scenario.robot_count)
    try:
        check_startup_timeout(args.startup_timeout)
        check_checkpoint(args.checkpoint)
        options = run_options_from_args(args)
        options.check_period(scenario.run.dt_s)
        keys = run_keys(args, scenario.robot_count)
        check_served_size(scenario, keys.run_id, options.to_wire())
        robots = scenario.robot_count
        network = Network.from_args(args, lease_s=check_lease(args.lease))
        if network.router_listen is None:
            network.check_members(robots, keys, viewer=viz is not None and viz.enabled)
    except WireError as exc:
        fail(str(exc))
    lease = ["--lease", f"{args.lease:g}"]
    world_argv = [*options.world_argv(), *lease, "--checkpoint", f"{args.checkpoint:g}"]
    with run_folder("credentials") as tmp:
        if network.router_listen is not None:
            try:
                network = prepare_credentials(network, Path(tmp) / "run", keys, robots)
                network.check_members(robots, keys, viewer=viz is not None and viz.enabled)
            except WireError as exc:
                fail(str(exc))
            print(
                f"note: a secure run: the router listens on {network.router_listen} (mutual "
                f"TLS, passwords, access control); members' folders in {network.credentials}"
                + (" (deleted at the end)" if args.credentials is None else "")
                + "; --insecure for an open run",
                file=sys.stderr,
            )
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
            mode=options.mode,
            pin=args.pin,
        )


def run_keys(args: argparse.Namespace, robots: int) -> KeySpace:
    """The run's key space: --run-id (default: a new one), or a prepared run's own."""
    secure_router = args.router is not None and not args.insecure
    if args.credentials is None or (secure_router and not args.credentials.exists()):
        return KeySpace(args.run_id or new_run_id(), args.prefix)
    from world.runtime.credentials import load_run

    run = load_run(args.credentials)
    if args.run_id is not None and args.run_id != run["run_id"]:
        raise WireError(
            f"--run-id: {args.run_id!r}, but --credentials were prepared for {run['run_id']!r}"
        )
    if args.prefix != DEFAULT_PREFIX and args.prefix != run["prefix"]:
        raise WireError(
            f"--prefix: {args.prefix!r}, but --credentials were prepared for {run['prefix']!r}"
        )
    if run["robots"] != robots:
        raise WireError(
            f"--credentials: prepared for {run['robots']} robots, the scenario has {robots}"
        )
    return KeySpace(run["run_id"], run["prefix"])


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
        # The record and the summary first: a logger serving the web viewer serves on until
        # Ctrl-C, and nothing waits for it.
        record.save(out)
        print(summary(scenario, record, wall_s, mode="inproc"))
        print(files_lines(out)[0], flush=True)
        if logger is not None and logger.serve_web:
            print("serving the web viewer until Ctrl-C", file=sys.stderr)
    if viz is not None and viz.save is not None:
        print(files_lines(out, viz.save)[1])
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
