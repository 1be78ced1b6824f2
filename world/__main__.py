"""`python -m world`: the world process of a distributed run (world/runtime/process.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from world.model.scenario import Scenario, ScenarioError
from world.model.scenario_file import (
    default_scenario,
    load_scenario,
    scenario_from_json,
    with_overrides,
)
from world.runtime.cli import (
    add_checkpoint_argument,
    add_insecure_argument,
    add_session_arguments,
    add_startup_timeout_argument,
    add_version_argument,
    check_checkpoint,
    check_open_router,
    check_out_file,
    check_startup_timeout,
    config_from_args,
    fail,
    setup_logging,
)
from world.runtime.codec import WireError
from world.runtime.keys import KeySpace
from world.runtime.options import add_run_option_arguments, check_seconds, run_options_from_args
from world.runtime.process import DEFAULT_STEP_TIMEOUT_S, STEP_TIMEOUT_FACTOR, run_world
from world.runtime.served import check_served_size
from world.runtime.session import DEFAULT_ENDPOINT, StopFlag, check_endpoint


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m world",
        description="The world of a distributed run: owns the plant, serves the scenario, "
        "applies the agents' inputs (lockstep or on the wall clock) and writes the run record.",
    )
    parser.add_argument("--run-id", required=True, help="the run's id (its key space)")
    parser.add_argument(
        "--scenario",
        type=Path,
        help="TOML scenario, or the JSON of a resolved one (default: the paper's)",
    )
    parser.add_argument(
        "--robots", type=int, help="no --scenario: a default N-robot scenario (polygon, ring)"
    )
    parser.add_argument("--seed", type=int, help="override run.seed")
    parser.add_argument("--duration", type=float, help="override run.duration_s (seconds)")
    parser.add_argument("--out", type=Path, default=Path("run.npz"), help="run record (.npz)")
    parser.add_argument(
        "--router",
        metavar="ENDPOINT",
        help="open the session as a Zenoh router listening here (agents then --connect to it)",
    )
    add_startup_timeout_argument(parser, what="the agents")
    parser.add_argument(
        "--step-timeout",
        type=float,
        default=DEFAULT_STEP_TIMEOUT_S,
        metavar="SECONDS",
        help="lockstep: fail the run when a step's reports take longer than this, or than "
        f"{STEP_TIMEOUT_FACTOR:g} x the slowest step so far (default: %(default)s)",
    )
    add_checkpoint_argument(parser)
    add_insecure_argument(parser)
    add_run_option_arguments(parser)
    add_version_argument(parser)
    parser.add_argument(
        "--wait-viz",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="before step 0, wait up to this long for the Rerun logger (default: no wait)",
    )
    parser.add_argument(
        "--wait-launcher",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="before step 0, wait up to this long for the launcher to have seen every robot "
        "ready (default: no wait)",
    )
    add_session_arguments(parser, listen_default=DEFAULT_ENDPOINT, peer_default=None)
    return parser


def read_scenario(args: argparse.Namespace) -> Scenario:
    try:
        if args.scenario is not None and args.robots is not None:
            raise ScenarioError("give --scenario or --robots, not both")
        if args.scenario is None:
            scenario = default_scenario(5 if args.robots is None else args.robots)
        elif args.scenario.suffix == ".json":
            try:
                text = args.scenario.read_text()
            except OSError as exc:
                raise ScenarioError(f"cannot read {str(args.scenario)!r}: {exc.strerror}") from None
            scenario = scenario_from_json(text)
        else:
            scenario = load_scenario(args.scenario)
        return with_overrides(scenario, seed=args.seed, duration_s=args.duration)
    except (ScenarioError, ValueError) as exc:
        fail(f"--scenario: {exc}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = setup_logging("world")
    scenario = read_scenario(args)
    check_out_file(args.out)
    try:
        check_seconds("--wait-viz", args.wait_viz, 0, 600)
        check_seconds("--wait-launcher", args.wait_launcher, 0, 600)
        check_startup_timeout(args.startup_timeout)
        options = run_options_from_args(args)
        options.check_period(scenario.run.dt_s)
        keys = KeySpace(args.run_id, args.prefix)
        check_served_size(scenario, keys.run_id, options.to_wire())
        check_checkpoint(args.checkpoint)
        check_seconds("--step-timeout", args.step_timeout, 0, 3600, lower_open=True)
        if args.router is not None:
            check_endpoint(args.router)
            if args.credentials is None:
                check_open_router(args.router, args.insecure, "--router")
        config = config_from_args(
            args,
            listen_default=DEFAULT_ENDPOINT,
            peer_default=None,
            router=args.router,
            member="world",
        )
    except WireError as exc:
        fail(str(exc))
    stop = StopFlag().install()
    log.debug(
        "run %s: %d robots, %d steps, %s",
        keys.run_id,
        scenario.robot_count,
        scenario.step_count,
        options.mode,
    )
    return run_world(
        scenario,
        keys,
        config,
        args.out,
        startup_timeout_s=args.startup_timeout,
        stop=stop,
        options=options,
        wait_viz_s=args.wait_viz,
        wait_launcher_s=args.wait_launcher,
        gone_grace_s=2 * args.lease + 1.0,  # the agents' grace for the world, the other way
        step_timeout_s=args.step_timeout,
        checkpoint_s=args.checkpoint,
    )


if __name__ == "__main__":
    raise SystemExit(main())
